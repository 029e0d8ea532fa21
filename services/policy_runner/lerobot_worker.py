"""Runs a LeRobot checkpoint for policy-runner, in the Python that has lerobot and torch (imports no bunny).

    python lerobot_worker.py CHECKPOINT_DIR DEVICE [TORCH_THREADS]

Frames on stdin/stdout: a 4-byte little-endian length, then an ``.npz``. The first frame out is
the hello (``hello.json``: the policy's type, its input and output features, their names and the
fps of the dataset it was trained on where ``train_config.json`` names one here, or ``error``).
Then each frame in is an observation (arrays keyed by feature; images HWC uint8, or ``reset``),
each frame out the actions (``actions`` (H, D), unnormalised) or ``error``.
ACT answers a chunk (``predict_action_chunk``); other policies one action from their own
``select_action`` (they keep their own queues).
"""

import io
import json
import struct
import sys
import traceback
from pathlib import Path

import numpy as np


def read_frame(f):
    head = f.read(4)
    if len(head) < 4:
        return None
    (n,) = struct.unpack("<I", head)
    return dict(np.load(io.BytesIO(f.read(n)), allow_pickle=False))


def write_frame(f, **arrays) -> None:
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    data = buf.getvalue()
    f.write(struct.pack("<I", len(data)) + data)
    f.flush()


def text(obj) -> np.ndarray:
    return np.frombuffer(json.dumps(obj).encode(), np.uint8)


def dataset_info(path: Path) -> dict:
    """The training dataset's info.json, where the checkpoint's train config names a root that exists."""
    try:
        root = json.loads((path / "train_config.json").read_text())["dataset"]["root"]
        return json.loads((Path(root) / "meta" / "info.json").read_text())
    except (OSError, KeyError, TypeError, ValueError):
        return {}


def main() -> int:
    path, device = Path(sys.argv[1]), sys.argv[2]
    threads = int(sys.argv[3]) if len(sys.argv) > 3 else 0
    out, sys.stdout = sys.stdout.buffer, sys.stderr  # only frames go to the pipe
    try:
        import torch

        if threads > 0:  # (0: torch's default, a thread per core)
            torch.set_num_threads(threads)
        from lerobot.configs.policies import PreTrainedConfig
        from lerobot.policies.factory import get_policy_class, make_pre_post_processors

        cfg = PreTrainedConfig.from_pretrained(path)
        cfg.device = device
        policy = get_policy_class(cfg.type).from_pretrained(path, config=cfg)
        policy.eval()
        pre, post = make_pre_post_processors(cfg, pretrained_path=str(path))
    except Exception as exc:
        write_frame(out, error=text(f"{type(exc).__name__}: {exc}"))
        return 1
    info = dataset_info(path)
    feats = info.get("features", {})
    hello = {"type": cfg.type, "fps": info.get("fps"),
             "inputs": {k: {"shape": list(f.shape), "names": feats.get(k, {}).get("names")}
                        for k, f in cfg.input_features.items()},
             "action": {"shape": list(cfg.output_features["action"].shape),
                        "names": feats.get("action", {}).get("names")},
             "chunk": cfg.type == "act", "torch_threads": torch.get_num_threads()}
    write_frame(out, hello=text(hello))
    image_keys = [k for k, f in cfg.input_features.items() if len(f.shape) == 3]
    while (frame := read_frame(sys.stdin.buffer)) is not None:
        try:
            if "reset" in frame:
                policy.reset()
                write_frame(out, actions=np.zeros((0, 0), np.float32))
                continue
            batch = {}
            for key, value in frame.items():
                t = torch.from_numpy(np.ascontiguousarray(value))
                batch[key] = t.permute(2, 0, 1).float() / 255.0 if key in image_keys else t.float()
            batch = pre(batch)
            with torch.no_grad():
                actions = policy.predict_action_chunk(batch) if hello["chunk"] else policy.select_action(batch)
            actions = post(actions)
            write_frame(out, actions=actions.reshape(-1, actions.shape[-1]).cpu().numpy().astype(np.float32))
        except Exception as exc:
            traceback.print_exc(file=sys.stderr)
            write_frame(out, error=text(f"{type(exc).__name__}: {exc}"))
    return 0


if __name__ == "__main__":
    sys.exit(main())
