#!/usr/bin/env bash
# The benchmark and a short training run on a GPU machine, results as JSON in OUT_DIR.
#
#     bash eval/bench/gpu.sh [OUT_DIR]          # default OUT_DIR: bench-gpu/
#
# Run from the repository root on a machine whose python already has a CUDA jax (jax[cuda12] or
# jax[cuda13]). It installs pyproject.toml's requirements (`pip install -e .`; the CUDA jax
# already satisfies jax's). On a machine without network, put the missing wheels in .whl/ first
# (e.g. `pip download --only-binary=:all: -d .whl brax tyro gymnasium mujoco ...` elsewhere). Then it
# writes OUT_DIR/bench.json (physics, env and training rates; the same `python -m eval.bench`
# as on CPU) and OUT_DIR/train.json (a 4 M-step main job: steps/s and greedy success).
set -euo pipefail
out="${1:-bench-gpu}"
mkdir -p "$out"
python3 - <<'EOF'
import jax, sys
print("jax", jax.__version__, "backend", jax.default_backend(), jax.devices())
sys.exit(0 if jax.default_backend() == "gpu" else "error: this python's jax sees no GPU; install jax[cuda12] first")
EOF
if [ -d .whl ]; then
  python3 -m pip install -q --no-index --no-deps --target /tmp/blimpjax-site .whl/*.whl
  export PYTHONPATH="/tmp/blimpjax-site:${PYTHONPATH:-}"
else
  python3 -m pip install -q -e .  # pyproject.toml's requirements; the installed CUDA jax satisfies jax's
fi
export PYTHONPATH="$PWD:${PYTHONPATH:-}" PYTHONUNBUFFERED=1
python3 -m eval.bench --sizes 256 4096 16384 65536 --train-sizes 4096 16384 65536 --gym-steps 500 \
  --peers-budget 0 --json "$out/bench.json" | tee "$out/bench.log"
name="gpu-bench-$(date +%Y%m%d-%H%M%S)"
python3 -m train.qrdqn --num-envs 16384 --total-steps 4096000 --eval-episodes 1000 --name "$name" 2>&1 | tee "$out/train.log"
python3 - "$out" "checkpoints/runs/$name" <<'EOF'
import csv, json, pathlib, sys
out, run = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
rows = list(csv.DictReader((run / "metrics.csv").open()))
rates = sorted(float(r["steps_per_s"]) for r in rows[1:])
result = json.loads((run / "results.json").read_text())
summary = {"env_steps_per_s_median": rates[len(rates) // 2] if rates else None, "train_wall_s": float(rows[-1]["wall_s"]),
           "success_rate": result["members"][0].get("success_rate")}
(out / "train.json").write_text(json.dumps(summary, indent=2))
print(summary)
EOF
