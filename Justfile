# mwl tasks. `just setup` once, then `just demo` (the main job) or `just test`.

venv := ".venv"
python := venv + "/bin/python"

# Create .venv and install mwl with every extra and its dev tools (torch first, pinned; which build it is depends on the index: docs/training.md, "torch on a GPU machine").
setup:
    test -x {{python}} || python3 -m venv {{venv}}
    {{python}} -m pip install -q --upgrade pip
    {{python}} -m pip install -q "torch==2.13.0"
    {{python}} -m pip install -q -e ".[all,dev]"

# The main job: synth corpus -> shards -> train tiny -> predict -> summary table.
demo: setup
    {{python}} -m data_tools.demo

# The whole test suite (what CI runs).
test: setup
    {{python}} -m pytest -q

# Every benchmark; rewrites BENCHMARKS.md.
bench: setup
    {{python}} -m benchmarks.run_all

# The learning benchmark: train configs/learning.yaml ~40 min on the CPU, generate unseen meshes, score them.
bench-learning *ARGS: setup
    {{python}} -m benchmarks.bench_learning {{ARGS}}

# The GPU check (one GPU, <= 8 minutes): training step time, tokens/s and peak memory vs the memory
# model for small and paper at 1K/4K/16K faces, with and without checkpointing and compile, and
# generation tokens/s per cache mode; writes benchmarks/results/gpu.md and gpu.json.
gpu-check *ARGS: setup
    {{python}} -m benchmarks.gpu_check {{ARGS}}

# Ruff lint and format check.
lint: setup
    {{venv}}/bin/ruff check mwl data_tools tests benchmarks
    {{venv}}/bin/ruff format --check mwl data_tools tests benchmarks
