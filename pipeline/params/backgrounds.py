"""Schema of params.yaml `backgrounds`: photo ids and splits, the board, the simulated camera."""

from __future__ import annotations

from core.params import Float, Int, Section, Seq, Spec, Text

BOARD = Section(
    {
        "squares": Int(lo=3),
        "square_size": Float(lo=0, lo_open=True),
        "margin": Float(lo=0),
        "block_size": Float(lo=0, lo_open=True),
        "levels": Int(lo=1),
        "origin_in_torso": Seq(Float(), length=3),
    }
)

CAMERA = Section(
    {
        "size": Seq(Int(lo=16), length=2),
        "fx": Float(lo=0, lo_open=True),
        "fy": Float(lo=0, lo_open=True),
        "cx": Float(),
        "cy": Float(),
        "dist": Seq(Float(), length=5),
    }
)

SECTION: dict[str, Spec] = {
    "backgrounds": Section(
        {
            "source": Text(),  # synthetic, or a folder of photos
            "ids": Seq(Text(), min_len=1, unique=True),
            "val": Seq(Text(), unique=True),
            "distractors": Seq(Text(), unique=True),
            "board": BOARD,
            "camera": CAMERA,
            "calibration_views": Int(lo=1),
            "supersample": Int(lo=1, hi=4),
            "sensor": Section(
                {
                    "blur_px": Float(lo=0),
                    "shot_noise": Float(lo=0),
                    "read_noise": Float(lo=0),
                    "vignetting": Float(lo=0, hi=1),
                }
            ),
        }
    )
}
