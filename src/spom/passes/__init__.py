"""Dataset-scale passes: the work that grows with the dataset, in bounded memory, resumable,
sliced for N machines (`--shard I/N`) or spread over a Ray cluster (`--ray`).

- shard.py         which episodes a shard holds; chunks of episodes
- features.py      `spom features`: every frozen feature (and narrative) a preset needs, into the cache
- label.py         `spom label`: P(success) and the decision for every episode, one row each, resumable
- ray_pipeline.py  both passes as Ray Data pipelines (the optional `spom[ray]` extra)

docs/scale.md says how to run them.
"""
