"""Schema of params.yaml `ik`: the label mode, the grasp sequence and the solver."""

from __future__ import annotations

from core.params import Choice, Float, Int, Section, Seq, Spec

SOLVER = Section(
    {
        "orientation_cost": Float(lo=0),
        "approach": Seq(Float(), length=3),
        "posture_cost": Float(lo=0),
        "posture": Seq(Float(), length=6),
        "max_iters": Int(lo=1),
        "polish_iters": Int(lo=0),
        "step_tol": Float(lo=0, lo_open=True),
        "position_tol": Float(lo=0, lo_open=True),
        "damping": Float(lo=0),
    }
)

SECTION: dict[str, Spec] = {
    "ik": Section(
        {
            "target": Choice(("grid", "actual")),
            "rest": Seq(Float(), length=6),  # within the joint limits: checked by pipeline.ik
            "prepare_in_board": Seq(Float(), length=3),
            "hover": Section({"B": Float(lo=0, lo_open=True), "C": Float(lo=0, lo_open=True)}),
            "reach_tol": Float(lo=0, lo_open=True),
            "workers": Int(lo=1),
            "solver": SOLVER,
        }
    )
}
