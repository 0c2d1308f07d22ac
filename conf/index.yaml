# The database index of top-k retrieval (colonmapper.index): localize's node scores and retrieval_scale's benchmark.
kind: auto          # auto: exact below `crossover` rows, IVF above | exact (a matmul) | flat | ivf | hnsw (faiss)
crossover: 10000    # database rows from which IVF answers faster than exact search (faiss flat) at top-1 and recall@1
                    # >= 0.95 of exact search's (benchmarks/retrieval_scale.py, docs/results.md); below it, the matmul
ivf:
  nlist: auto       # lists: auto = the power of two nearest sqrt(rows)
  nprobe: 32        # lists searched per query
  train_size: 64    # k-means on at most train_size x nlist rows
hnsw:
  m: 32
  ef_construction: 80
  ef_search: 64
gpu: auto           # GPU faiss when installed with a GPU present | true (required) | false
k: 100              # map images each query retrieves from a faiss index (localize: >= 7 x the largest node's images)
