#!/usr/bin/env bash
# Load an exported dataset with the real `lerobot` package (its own virtualenv and torch) and check it.
#
#   bench/lerobot_roundtrip.sh [DATASET_DIR]
#
# Without DATASET_DIR it exports one first: `xdiff export lerobot --task $TASK` from $RAW (+ $OUTPUTS).
# Side venv: $LEROBOT_VENV (default /tmp/lerobot-venv), built once with lerobot==$LEROBOT_VERSION
# (about 4 min and 8 GB: lerobot pins its own torch, which must not enter the project's venv).
# Checks: frame and episode counts, state/action of a few frames against the parquet file read with
# pyarrow, and that the video frames decode (against PyAV's own decode of the same file).
# Last line: lerobot_roundtrip_ok=1 (or 0).
set -euo pipefail
cd "$(dirname "$0")/.."

LEROBOT_VERSION="${LEROBOT_VERSION:-0.4.4}"
LEROBOT_VENV="${LEROBOT_VENV:-/tmp/lerobot-venv}"
PROJECT_PYTHON="${PROJECT_PYTHON:-.venv/bin/python}"
TASK="${TASK:-push_plate}"
RAW="${RAW:-data/raw}"
OUTPUTS="${OUTPUTS:-data/outputs}"
DATASET="${1:-}"

if [ ! -x "$LEROBOT_VENV/bin/python" ] || ! "$LEROBOT_VENV/bin/python" -c "import lerobot" 2>/dev/null; then
  echo "building $LEROBOT_VENV with lerobot==$LEROBOT_VERSION"
  python3 -m venv "$LEROBOT_VENV"
  "$LEROBOT_VENV/bin/pip" install -q "lerobot==$LEROBOT_VERSION" 2>&1 | grep -v "^WARNING: Location" || true
fi

if [ -z "$DATASET" ]; then
  DATASET="$(mktemp -d)/xdiff_${TASK}"
  echo "exporting $TASK from $RAW to $DATASET"
  PYTHONPATH="$PWD" "$PROJECT_PYTHON" -c "from pipeline.cli import main; main()" \
    export lerobot --task "$TASK" --raw "$RAW" --outputs "$OUTPUTS" --out "$DATASET"
fi

HF_HUB_OFFLINE=1 HF_DATASETS_OFFLINE=1 "$LEROBOT_VENV/bin/python" - "$DATASET" <<'EOF'
import importlib.metadata
import json
import sys
import time
from pathlib import Path

import av
import numpy as np
import pyarrow.parquet as pq
from lerobot.datasets.lerobot_dataset import LeRobotDataset

root = Path(sys.argv[1])
info = json.loads((root / "meta/info.json").read_text())
print(f"lerobot {importlib.metadata.version('lerobot')}, torch {importlib.metadata.version('torch')}, "
      f"dataset {root} (codebase_version {info['codebase_version']})")
data = pq.read_table(sorted((root / "data").glob("chunk-*/file-*.parquet"))[0]).to_pandas()
episodes = pq.read_table(sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))[0]).to_pandas()
video_keys = [k for k, f in info["features"].items() if f["dtype"] == "video"]


def load(backend):
    start = time.perf_counter()
    ds = LeRobotDataset(f"xdiff/{root.name}", root=root, video_backend=backend)
    item = ds[0]  # decodes a frame of every camera
    return ds, time.perf_counter() - start


ok = True
ds, backend, seconds = None, None, 0.0
for candidate in (None, "pyav"):  # LeRobot's default (torchcodec where importable), then PyAV
    try:
        ds, seconds = load(candidate)
        backend = ds.video_backend
        break
    except Exception as exc:  # report and try the next decoder
        print(f"video backend {candidate or 'default'}: {type(exc).__name__}: {str(exc).splitlines()[0][:200]}")
if ds is None:
    print("lerobot_roundtrip_ok=0")
    sys.exit(1)
print(f"loaded with video_backend={backend} in {seconds:.1f}s")

def check(name, cond, detail=""):
    global ok
    ok &= bool(cond)
    print(f"{'ok  ' if cond else 'FAIL'} {name} {detail}")

check("frames", len(ds) == len(data) == info["total_frames"], f"lerobot={len(ds)} parquet={len(data)}")
check("episodes", ds.num_episodes == len(episodes) == info["total_episodes"], f"lerobot={ds.num_episodes}")
rng = np.random.default_rng(0)
picks = sorted({0, len(ds) - 1, *rng.integers(0, len(ds), 4).tolist()})
for idx in picks:
    item = ds[idx]
    row = data[data["index"] == idx].iloc[0]
    for key in ("observation.state", "action"):
        want = np.asarray(row[key], dtype=np.float32)
        got = item[key].numpy()
        same = np.array_equal(np.isnan(want), np.isnan(got)) and np.allclose(got[~np.isnan(got)], want[~np.isnan(want)])
        check(f"{key}[{idx}]", same, f"episode {int(row['episode_index'])} frame {int(row['frame_index'])}")
    ep = episodes[episodes["episode_index"] == row["episode_index"]].iloc[0]
    for key in video_keys:
        img = item[key].numpy()
        h, w, c = info["features"][key]["shape"]
        t = float(ep[f"videos/{key}/from_timestamp"]) + float(row["timestamp"])
        path = root / info["video_path"].format(video_key=key, chunk_index=int(ep[f"videos/{key}/chunk_index"]),
                                                file_index=int(ep[f"videos/{key}/file_index"]))
        with av.open(str(path)) as container:
            ref = next(f for f in container.decode(video=0) if abs(float(f.time) - t) < 1e-4)
            ref = ref.to_ndarray(format="rgb24").astype(np.float32) / 255.0
        err = float(np.abs(img.transpose(1, 2, 0) - ref).max()) if img.shape == (c, h, w) else float("inf")
        check(f"{key}[{idx}] decodes", img.shape == (c, h, w) and err < 2 / 255, f"shape {tuple(img.shape)} max diff {err:.4f}")
print(f"lerobot_roundtrip_ok={int(ok)}")
sys.exit(0 if ok else 1)
EOF
