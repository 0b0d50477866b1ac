"""Speed measurements, one module per kind: the train step against a PyTorch twin (`step`,
`torch_twin`, `flops`), K vmapped runs against K lone ones (`multirun`), the data pipeline
(`data`), forward kinematics (`fk`), the machine and its matmul peaks (`machine`), synthetic
inputs (`inputs`); `suite` is `posebert-jax bench`, the scripts in benchmarks/ call the rest."""
