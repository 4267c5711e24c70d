# mwl tasks. `just setup` once, then `just demo` (the main job) or `just test`.

venv := ".venv"
python := venv + "/bin/python"
lock_file := "requirements.lock"
# The torch release the lock holds (its version, not its build: CPU or CUDA is the machine's choice).
torch := "2.13.0"

# Create .venv from requirements.lock (the exact versions CI tested) and install mwl into it.
# A no-op, with no network, when .venv already matches: a stamp holds the hash of the lock and of
# the files the install builds from (pyproject.toml, setup.py, the C sources: traversal loop, voxelizer, OBJ reader).
setup:
    #!/usr/bin/env bash
    set -euo pipefail
    want="$(cat {{lock_file}} pyproject.toml setup.py mwl/tokenizer/_traverse.c mwl/_voxels.c mwl/_obj.c | sha256sum | cut -d' ' -f1)"
    stamp="{{venv}}/mwl-setup.sha256"
    if [ -x {{python}} ] && [ "$(cat "$stamp" 2>/dev/null)" = "$want" ]; then exit 0; fi
    rm -f "$stamp"
    test -x {{python}} || python3 -m venv {{venv}}
    {{python}} -m pip install -q -r {{lock_file}}
    {{python}} -m pip install -q --no-deps -e .
    echo "$want" > "$stamp"

# Rewrite requirements.lock with pip-tools' pip-compile, keeping every version it already holds.
# `just lock --upgrade` moves all to the newest the ranges allow, `just lock -P NAME==VERSION` one.
lock *ARGS: setup
    CUSTOM_COMPILE_COMMAND="just lock" {{venv}}/bin/pip-compile --quiet --extra data --extra viz --extra hub --extra dev \
        --allow-unsafe --strip-extras --no-emit-index-url --no-emit-find-links \
        --upgrade-package "torch=={{torch}}" --output-file {{lock_file}} {{ARGS}} pyproject.toml
    # the local build label (2.13.0+cpu here) would refuse a CUDA build of the same release
    sed -i -E 's/^torch==([^+ ]+)\+[A-Za-z0-9.]+/torch==\1/' {{lock_file}}

# The main job: synth corpus -> shards -> train tiny -> predict -> summary table.
demo: setup
    {{python}} -m data_tools.demo

# The whole test suite (what CI runs).
test: setup
    {{python}} -m pytest -q

# The newest-versions check: a second venv (work/ci-newest) with the newest releases the
# ranges in pyproject.toml allow, and a smoke of the whole product on it (what CI runs after the suite).
newest:
    bash .ci/newest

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
    {{venv}}/bin/ruff check mwl data_tools tests benchmarks .ci
    {{venv}}/bin/ruff format --check mwl data_tools tests benchmarks .ci
