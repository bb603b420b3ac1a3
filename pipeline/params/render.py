"""Schema of params.yaml `render`: workers, JPEG quality, pose noise, light, photo, material, shadow."""

from __future__ import annotations

from core.params import Float, Int, Section, Seq, Spec


def _range(lo: float | None = None, hi: float | None = None) -> Seq:
    return Seq(Float(lo=lo, hi=hi), length=2, ordered=True)


NOISE = Section(
    {
        "scale": Float(lo=0, hi=1, hi_open=True),
        "rot_xy_deg": Float(lo=0, hi=90),
        "rot_z_deg": Float(lo=0, hi=180),
        "displacement": Float(lo=0),
    }
)

SECTION: dict[str, Spec] = {
    "render": Section(
        {
            "workers": Int(lo=0),  # 0 = all cores
            "jpeg_quality": Int(lo=1, hi=100),
            "noise": NOISE,
            "light": Section(
                {
                    "elevation_deg": _range(0, 90),
                    "azimuth_deg": _range(-360, 720),
                    "intensity": _range(0),
                    "ambient": _range(0),
                    "tint": Float(lo=0, hi=1),
                }
            ),
            "background": Section({"contrast": _range(0), "lightness": _range(-255, 255)}),
            "material": Section({"roughness": Float(lo=0, hi=1), "grain": Float(lo=0)}),
            "shadow": Section({"strength": _range(0, 1), "blur_px": Float(lo=0)}),
        }
    )
}
