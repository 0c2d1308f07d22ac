# colonmapper frames video=VIDEO out=DIR: a video's frames as a folder of images (what `covis` reads)
defaults:
  - common
  - _self_
video: ???
out: ???
frames: null   # start:stop:step of the video's frames (default: all; then a folder frame id equals the video frame)
ext: png       # png | jpg
