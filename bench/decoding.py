"""The grounded head's two decodings, side by side on one trained model: the same checkpoint,
the same validation samples, evaluated once with each.

    python -m bench.decoding                        # models/, mean and mode
    python -m bench.decoding --checkpoint data/learning/<recipe>/models --max-samples 600

`mean`: the attention-weighted box and the expected joints under the cell distribution (what
training optimises, and what the MSE rewards: it hedges between candidate blocks); `mode`: the
top anchor's box and the IK table's joints of the argmax cell (what a robot executes: one block,
one cell). Runs the evaluate stage's own code (`pipeline.evaluate.run`) on a copy of the model
file whose config names the decoding, into a temporary folder per decoding; prints MSE, both
controls, mAP, reach success and wrong object per decoding and per validation background, and
writes them to reports/bench/decoding.json (`--json PATH` elsewhere). The detector is the same
under both, so mAP is too (a check that only the decoding changed).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from bench.figures import run_cli, write_figures
from model.config import DECODES

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("mse", "constant_mse", "shuffled_sentence_mse", "map50", "reach_success_rate", "wrong_object_rate")


def decoded_copy(checkpoint: Path, decode: str, out_dir: Path) -> Path:
    """A copy of the model file whose config decodes the grounded head by `decode` (same weights)."""
    from model.checkpoint import MODEL_FILE, read_record, save_record

    src = checkpoint / MODEL_FILE if checkpoint.is_dir() else checkpoint
    record = read_record(src)
    if record["config"].get("fusion") != "grounded":
        raise SystemExit(f"{src}: fusion {record['config'].get('fusion')!r}: only the grounded head has decodings")
    out_dir.mkdir(parents=True)
    save_record(out_dir / MODEL_FILE, {**record, "config": {**record["config"], "decode": decode}})
    return out_dir


def evaluate_checkpoint(models: Path, max_samples: int | None) -> dict[str, Any]:
    """metrics.json's headline and per-background figures of the model folder `models`, by the
    evaluate stage's own code on the workspace's data (reports into a temporary folder)."""
    import pipeline.evaluate as evaluate
    from core.workspace import stage_paths
    from pipeline.params import backgrounds, ik, load_params

    params = load_params(backgrounds.SECTION, ik.SECTION, evaluate.evaluate_params.SECTION)
    if max_samples is not None:
        params["evaluate"]["max_samples"] = max_samples
    inputs = stage_paths("evaluate")
    with tempfile.TemporaryDirectory() as tmp:
        metrics = evaluate.run(
            params,
            inputs["shards"],
            models,
            inputs["etr"],
            inputs["ik"],
            inputs["calibration"],
            Path(tmp) / "reports",
            progress=False,
        )
    val = metrics["val_split"]
    return {
        "val": {k: val[k] for k in ("samples", *FIELDS)},
        "val_per_background": {bg: {k: row[k] for k in FIELDS} for bg, row in metrics["val_per_background"].items()},
    }


def evaluate_with(decode: str, checkpoint: Path, max_samples: int | None) -> dict[str, Any]:
    """evaluate_checkpoint of `checkpoint` decoded by `decode`."""
    with tempfile.TemporaryDirectory() as tmp:
        return evaluate_checkpoint(decoded_copy(checkpoint, decode, Path(tmp) / "models"), max_samples)


def print_figures(results: dict[str, dict[str, Any]], label: str) -> None:
    """One row per result (MSE, x constant, shuffled / model, mAP, reach, wrong object), then its
    validation backgrounds."""
    print(f"{label:8} {'MSE':>8} {'x const':>8} {'shuf/model':>10} {'mAP@0.5':>8} {'reach':>6} {'wrong':>6}")
    for name, r in results.items():
        rows = {name: r["val"], **{f"  {bg}": row for bg, row in r["val_per_background"].items()}}
        for tag, v in rows.items():
            print(
                f"{tag:8} {v['mse']:8.5f} {v['mse'] / v['constant_mse']:8.2f} "
                f"{v['shuffled_sentence_mse'] / v['mse']:10.2f} {v['map50']:8.3f} "
                f"{v['reach_success_rate']:6.3f} {v['wrong_object_rate']:6.3f}"
            )


def main(argv: Sequence[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m bench.decoding", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", type=Path, default=ROOT / "models")
    ap.add_argument("--decodes", nargs="+", choices=DECODES, default=list(DECODES))
    ap.add_argument("--json", type=Path, help="where to write the figures (default reports/bench/decoding.json)")
    ap.add_argument("--max-samples", type=int, help="validation samples (default: params.yaml's evaluate.max_samples)")
    a = ap.parse_args(argv)
    results = {d: evaluate_with(d, a.checkpoint, a.max_samples) for d in a.decodes}
    print(f"{a.checkpoint}: {next(iter(results.values()))['val']['samples']} validation samples")
    print_figures(results, "decode")
    path = write_figures("decoding", {"checkpoint": str(a.checkpoint), "decodes": results}, a.json)
    print(f"wrote {path}")


if __name__ == "__main__":
    sys.exit(run_cli(main))
