# marl-edit pretrain anchors: k-means prototypes of agent 0's real train futures.
k: 9
seed: 0
horizon: 50             # steps of 0.1 s
min_speed: 1.0          # [m/s] windows with a slower agent 0 at t_now are skipped
dataset: null           # null: NGSIM train/ (built in $MARL_EDIT_CACHE); highway-env traffic without data
out: null               # null: $MARL_EDIT_CACHE/anchors/anchors_k<k>_s<seed>.pt
install: false          # true: also copy over marl_edit/assets/anchors_ngsim_k9.pt
quiet: false
