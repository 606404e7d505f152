"""The application: the scene format and render orchestration (`_scene`), the command
line, one module per command (`_cli`), the editor (`_edit`) and the benchmarks
(`_bench`). It depends on the library and never the reverse (tests/test_layers.py)."""
