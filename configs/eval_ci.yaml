# marl-edit eval on a tiny budget: the whole harness in seconds (the CI test runs it).
methods: [editor, random, bo, advsim, strive]
ablation: []
checkpoint: default
planners: [idm]
sets: [highway]
n_bases: 2
pool_seed: 1000
budget: 2
seeds: [0]
out: eval-ci-out
threads: 1
device: cpu
quiet: true
