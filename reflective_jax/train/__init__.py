"""Sharded training: ``mesh`` (mesh, rules, shardings), ``optim`` (AdamW groups, freeze,
schedules), ``step`` (TrainState, sharded init, jitted step), ``inputs`` (dataset or
synthetic batches on the mesh), ``checkpoint`` (orbax run directories,
``load_for_inference``), ``metrics`` (FLOPs/MFU, JSONL, TensorBoard, tqdm), ``config``
(``TrainConfig``) and ``loop`` (``reflective-jax train``)."""
