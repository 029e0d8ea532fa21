"""What the real ``lerobot`` sees in a dataset: run with the Python of a venv that has lerobot (not bunny).

    python read.py ROOT OUT_DIR BACKEND INDEX [INDEX ...]

Writes ``OUT_DIR/seen.json`` (metadata, the frames at INDEX..., every batch of a torch DataLoader, an
action chunk by ``delta_timestamps``) and ``OUT_DIR/images.npz`` (the decoded video frames at INDEX...,
HWC uint8). The test that runs it makes the assertions.
"""

import json
import sys
from pathlib import Path

import numpy as np
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata


def plain(v):
    return v.tolist() if isinstance(v, torch.Tensor | np.ndarray) else v


def main() -> None:
    root, out, backend, indices = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], [int(i) for i in sys.argv[4:]]
    meta = LeRobotDatasetMetadata("bunny/export", root=root)
    ds = LeRobotDataset("bunny/export", root=root, video_backend=backend)
    seen = {"fps": ds.fps, "num_episodes": ds.num_episodes, "num_frames": ds.num_frames,
            "features": {k: {"dtype": f["dtype"], "shape": list(f["shape"]), "names": f.get("names")}
                         for k, f in ds.features.items()},
            "camera_keys": ds.meta.camera_keys, "tasks": list(meta.tasks.index),
            "stats_keys": sorted(meta.stats), "episodes": [], "frames": [], "batches": []}
    for e in range(meta.total_episodes):
        ep = meta.episodes[e]
        seen["episodes"].append({k: plain(v) for k, v in ep.items()})
    images = {}
    for i in indices:
        item = ds[i]
        seen["frames"].append({k: plain(v) for k, v in item.items() if k not in ds.meta.camera_keys})
        for cam in ds.meta.camera_keys:  # CHW float in [0, 1] -> HWC uint8
            images[f"{i}/{cam}"] = (item[cam].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
    loader = torch.utils.data.DataLoader(ds, batch_size=16, shuffle=True, num_workers=0)
    for batch in loader:
        seen["batches"].append({k: list(v.shape) for k, v in batch.items() if isinstance(v, torch.Tensor)})
    chunked = LeRobotDataset("bunny/export", root=root, video_backend=backend,
                             delta_timestamps={"action": [k / ds.fps for k in range(4)]})
    item = chunked[indices[0]]
    seen["action_chunk"] = {"action": plain(item["action"]), "is_pad": plain(item["action_is_pad"])}
    out.mkdir(parents=True, exist_ok=True)
    (out / "seen.json").write_text(json.dumps(seen))
    np.savez(out / "images.npz", **images)


if __name__ == "__main__":
    main()
