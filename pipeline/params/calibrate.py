"""Schema of params.yaml `calibrate`: intrinsics source, PnP and the reprojection bound."""

from __future__ import annotations

from core.params import Choice, Float, Int, Nullable, Section, Seq, Spec

KNOWN = Section({"K": Seq(Seq(Float(), length=3), length=3), "dist": Seq(Float(), length=5)})

SECTION: dict[str, Spec] = {
    "calibrate": Section(
        {
            "intrinsics": Choice(("views", "known")),
            "known": Nullable(KNOWN),
            "min_views": Int(lo=1),
            "pnp": Section(
                {
                    "reproj_threshold_px": Float(lo=0, lo_open=True),
                    "confidence": Float(lo=0, hi=1, lo_open=True, hi_open=True),
                    "iterations": Int(lo=1),
                }
            ),
            "max_rmse_px": Float(lo=0, lo_open=True),
        }
    )
}
