"""Schema of params.yaml `evaluate`: batching, device, detection matching, the report's pictures."""

from __future__ import annotations

from core.params import Float, Int, Section, Spec, Text

SECTION: dict[str, Spec] = {
    "evaluate": Section(
        {
            "batch_size": Int(lo=1),
            "workers": Int(lo=0),
            "device": Text(),  # auto, cpu or cuda[:N]: checked by pipeline.evaluate
            "iou_threshold": Float(lo=0, hi=1, lo_open=True),
            "score_threshold": Float(lo=0, hi=1),
            "max_detections": Int(lo=1),
            "reach_radius": Float(lo=0, lo_open=True),
            "examples": Int(lo=0),
            "example_score": Float(lo=0, hi=1),
            "max_samples": Int(lo=0),  # 0 = all
            "train_samples": Int(lo=0),  # 0 = none
        }
    )
}
