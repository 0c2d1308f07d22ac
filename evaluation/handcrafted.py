"""A handcrafted global descriptor that needs no training: bag of RootSIFT words with tf-idf."""

from __future__ import annotations

import cv2
import faiss
import numpy as np

from colonmapper.conf import load_conf

_CONF = load_conf("handcrafted")  # conf/handcrafted.yaml


class BagOfSiftWords:
    """Vocabulary by k-means (faiss) on RootSIFT descriptors of a sample of images; tf-idf, L2-normalised."""

    name = "handcrafted"

    def __init__(
        self,
        num_words: int = _CONF["num_words"],
        image_size: int = _CONF["image_size"],
        mask: np.ndarray | None = None,
        seed: int = _CONF["seed"],
        features: int = _CONF["features"],
    ):
        self.num_words, self.image_size, self.mask, self.seed = num_words, image_size, mask, seed
        self.sift = cv2.SIFT_create(nfeatures=features)
        self.vocab = None
        self.idf = None

    def _local(self, img: np.ndarray) -> np.ndarray:
        if img.shape[0] != self.image_size:
            img = cv2.resize(img, (self.image_size, self.image_size), interpolation=cv2.INTER_AREA)
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY) if img.ndim == 3 else img
        mask = None
        if self.mask is not None:
            mask = cv2.resize(self.mask, gray.shape[::-1], interpolation=cv2.INTER_NEAREST)
        _, d = self.sift.detectAndCompute(gray, mask)
        if d is None:
            return np.zeros((0, 128), np.float32)
        d = d / (np.abs(d).sum(1, keepdims=True) + 1e-7)
        return np.sqrt(d).astype(np.float32)  # RootSIFT

    def fit(self, images) -> "BagOfSiftWords":
        locs = [self._local(im) for im in images]
        x = np.concatenate([l for l in locs if len(l)]).astype(np.float32)
        k = min(self.num_words, max(2, len(x) // 40))
        km = faiss.Kmeans(128, k, niter=20, seed=self.seed, verbose=False)
        km.train(x)
        self.vocab = km.centroids
        self.index = faiss.IndexFlatL2(128)
        self.index.add(self.vocab)
        df = np.zeros(k)
        for l in locs:
            if len(l):
                df[np.unique(self.index.search(l, 1)[1][:, 0])] += 1
        self.idf = np.log((len(locs) + 1) / (df + 1)).astype(np.float32)
        return self

    def describe(self, images) -> np.ndarray:
        if self.vocab is None:
            raise RuntimeError("BagOfSiftWords.describe before fit")
        out = np.zeros((len(images), len(self.vocab)), np.float32)
        for i, im in enumerate(images):
            l = self._local(im)
            if len(l):
                words = self.index.search(l, 1)[1][:, 0]
                out[i] = np.bincount(words, minlength=len(self.vocab)) * self.idf
        n = np.linalg.norm(out, axis=1, keepdims=True)
        return out / np.maximum(n, 1e-12)
