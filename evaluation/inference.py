"""The model run over a split: predictions with the true and a shuffled sentence."""

from __future__ import annotations

from collections.abc import Sequence, Set
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from evaluation.params import EvalParams


def device_named(name: str) -> torch.device:
    """The device evaluate.device names: `auto` is CUDA when available, else the CPU."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@dataclass
class Inference:
    sample_ids: list[str]
    detections: list[dict[str, np.ndarray]]
    ground_truth: list[dict[str, np.ndarray]]
    joints: np.ndarray  # [N, 6] normalised predictions
    joints_shuffled: np.ndarray  # [N, 6] with every sentence replaced (see shuffled_sentences)
    images: dict[int, np.ndarray] = field(default_factory=dict)  # index -> RGB uint8 at the input size


def run_inference(
    model: Any,
    dataset: Any,
    collate: Any,
    shuffled_sentences: Sequence[str],
    meta_ids: Sequence[str],
    settings: EvalParams,
    device: torch.device,
    keep_images: Set[int] = frozenset(),
    progress: bool = True,
) -> Inference:
    """One pass over the dataset: the model's detections and joints, plus the joints for the
    shuffled sentences from the same image features (the model's alt_tokens, so the image is
    processed once). Rows must arrive in meta_ids order (checked)."""
    from torch.utils.data import DataLoader

    from model.checkpoint import encode

    loader = DataLoader(dataset, batch_size=settings.batch_size, num_workers=settings.workers, collate_fn=collate)
    ids, dets, gts, joints, shuffled = [], [], [], [], []
    images: dict[int, np.ndarray] = {}
    i0 = 0
    with torch.inference_mode():
        for batch in tqdm(loader, desc=f"evaluate: {dataset.split}", unit="batch", disable=not progress):
            b = len(batch["sample_id"])
            if list(batch["sample_id"]) != list(meta_ids[i0 : i0 + b]):
                raise RuntimeError(
                    f"loader order differs from the shards' at row {i0}: "
                    f"{batch['sample_id'][:2]} vs {list(meta_ids[i0 : i0 + 2])}"
                )
            x = batch["image"].to(device)
            tok, mask = encode(model.tokenizer, list(shuffled_sentences[i0 : i0 + b]))
            camera = batch["camera"].to(device) if "camera" in batch else None
            out, jp, js = model(
                list(x),
                batch["tokens"].to(device),
                batch["token_mask"].to(device),
                camera=camera,
                alt_tokens=tok.to(device),
                alt_mask=mask.to(device),
            )
            for k, d in enumerate(out):
                s = d["scores"].float().cpu().numpy()
                order = np.argsort(-s, kind="stable")
                order = order[s[order] >= settings.score_threshold][: settings.max_detections]
                dets.append(
                    {
                        "boxes": d["boxes"].float().cpu().numpy()[order],
                        "scores": s[order],
                        "labels": d["labels"].cpu().numpy()[order],
                    }
                )
                gts.append({"boxes": batch["boxes"][k].numpy(), "labels": batch["labels"][k].numpy()})
                if i0 + k in keep_images:
                    images[i0 + k] = (batch["image"][k].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
            joints.append(jp.float().cpu().numpy())
            shuffled.append(js.float().cpu().numpy())
            ids += list(batch["sample_id"])
            i0 += b
    if i0 != len(meta_ids):
        raise RuntimeError(f"the loader gave {i0} samples, the shards hold {len(meta_ids)}")
    return Inference(ids, dets, gts, np.concatenate(joints), np.concatenate(shuffled), images)
