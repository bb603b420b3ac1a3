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


def grounded_copy(checkpoint: Path, changes: dict[str, Any], out_dir: Path) -> Path:
    """A copy of the model file of a grounded head whose config has `changes` (flat keys; the same
    weights): an inference option of the head set otherwise."""
    from model.checkpoint import MODEL_FILE, read_record, save_record

    src = checkpoint / MODEL_FILE if checkpoint.is_dir() else checkpoint
    record = read_record(src)
    if record["config"].get("fusion") != "grounded":
        raise SystemExit(
            f"{src}: fusion {record['config'].get('fusion')!r}: {', '.join(changes)}: options of the grounded head"
        )
    out_dir.mkdir(parents=True)
    save_record(out_dir / MODEL_FILE, {**record, "config": {**record["config"], **changes}})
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


def evaluate_with(changes: dict[str, Any], checkpoint: Path, max_samples: int | None) -> dict[str, Any]:
    """evaluate_checkpoint of a copy of `checkpoint` with the grounded head's config `changes`."""
    with tempfile.TemporaryDirectory() as tmp:
        return evaluate_checkpoint(grounded_copy(checkpoint, changes, Path(tmp) / "models"), max_samples)


def compare(
    bench: str, checkpoint: Path, variants: dict[str, dict[str, Any]], max_samples: int | None, json: Path | None
) -> None:
    """Evaluate `checkpoint` once per variant (name -> config changes), print the figures side by
    side and write them as `bench`'s figures (reports/bench/<bench>.json or `json`)."""
    results = {name: evaluate_with(changes, checkpoint, max_samples) for name, changes in variants.items()}
    print(f"{checkpoint}: {next(iter(results.values()))['val']['samples']} validation samples")
    print_figures(results, "variant")
    path = write_figures(bench, {"checkpoint": str(checkpoint), "variants": results}, json)
    print(f"wrote {path}")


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
    compare("decoding", a.checkpoint, {d: {"decode": d} for d in a.decodes}, a.max_samples, a.json)


if __name__ == "__main__":
    sys.exit(run_cli(main))
