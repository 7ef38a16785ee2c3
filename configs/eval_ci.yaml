# marl-edit eval on a tiny budget: the whole harness in seconds (the CI test runs it).
methods: [editor, random, random-agents, bo, advsim, strive]
agent_editor_checkpoint: null   # the editor-agents row (tests/jobs/test_eval.py gives it a stand-in)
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
