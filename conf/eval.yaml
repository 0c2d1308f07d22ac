# colonmapper eval benchmark=[intra.json,cross.json] checkpoints=[a.pt,b.pt] out=DIR
defaults:
  - common
  - /bootstrap@_here_   # conf/bootstrap.yaml: paired intervals between checkpoints (as the suite's)
  - _self_
benchmark: ???
checkpoints: []
names: null            # display names of the checkpoints (default: file stems)
baselines: [untrained, handcrafted]
ap: trapezoidal        # trapezoidal (cirtorch, Radenović et al.: the paper's) | non_interpolated
center: none           # none (the paper's) | sequence: each descriptor minus its sequence's mean (over the benchmark's
                       # frames of that sequence), normalised again; takes out what one exploration shares in every frame
image_size: null       # resize frames when decoding (the model resizes anyway)
compare: null          # the row every other is compared with, by name (paired bootstrap over queries); null: the
                       # first checkpoint. With two or more models, table.md and results.json say beats / worse /
                       # within noise for each
input_size: null       # every network at one square input (compared rows should see the same input); null: each its own
out: ???
