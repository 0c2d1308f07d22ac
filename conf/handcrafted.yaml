# The handcrafted baseline of `eval` and `suite` (evaluation/handcrafted.py): bag of RootSIFT words with tf-idf,
# its vocabulary fitted by k-means on frames the benchmark does not query
num_words: 256      # vocabulary size
image_size: 256     # frames resized to this square before SIFT
features: 500       # SIFT keypoints per frame
seed: 0             # k-means
