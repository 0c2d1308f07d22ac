"""Mining: the training index, query sampling, positive pools (easy/semihard/hard), negative pools."""

from .index import POSITIVE_SOURCES, TrainIndex, build_index, restrict_positives
from .miner import (
    NEGATIVE_SOURCES,
    POSITIVE_MODES,
    MinedTriplets,
    choose_positive,
    mine,
    negative_mask,
    negative_pool,
    positive_pools,
    sample_queries,
    top_up_pool,
)

__all__ = [
    "TrainIndex",
    "build_index",
    "restrict_positives",
    "MinedTriplets",
    "mine",
    "choose_positive",
    "negative_mask",
    "negative_pool",
    "positive_pools",
    "sample_queries",
    "top_up_pool",
    "POSITIVE_MODES",
    "NEGATIVE_SOURCES",
    "POSITIVE_SOURCES",
]
