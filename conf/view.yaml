# colonmapper view dir=LOCALIZE_OUT  (or a map output folder): one HTML page, images embedded, no server
defaults:
  - common
  - _self_
dir: ???
out: null            # default: DIR/viewer.html
thumb: 160           # thumbnail width in pixels (query frames at twice this)
