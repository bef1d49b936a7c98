"""The stages, one module (or package) per command.

Entry points follow one scheme: `run_<stage>(cfg, inputs..., out)` is the stage itself, from its recipe
section(s) and paths, as the demo, the benchmarks and the tests call it; `run_<stage>_command(...)` is what
the CLI calls where a command line needs more than that (a recipe to resolve, flags, shards, a run folder
to pick), and ends in `run_<stage>`. A command whose line needs nothing more calls `run_<stage>` directly.
"""
