"""The cell head's last training phase: its cell MLP refitted alone on the training rows' true
target boxes, and the cells no training target stands in given no probability.

Inside the whole network's training the MLP learns from attention-weighted boxes, teacher-forced
and replayed true boxes, at the network's learning rate under its global gradient clip, and ends
undertrained: given the TRUE validation box it puts the square right at the right level in 0.74 of
the samples where the same MLP trained alone gets 0.9998 (`bench.cell_refit`). The refit reads
metadata only (no image): the boxes through the head's camera rays, the oracle's loss (the expected
joints' MSE plus the cells' cross-entropy), everything but the MLP and the rays' prior width frozen.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch.nn import functional as F

from model.grounding import GroundedReachHead
from model.training.batches import cell_index


@dataclass(frozen=True)
class RefitParams:
    """params.yaml `train.refit`."""

    steps: int  # batches of true-box rows (0 = no refit)
    batch: int
    lr: float
    support: bool  # then the cells of no training target get no probability


@dataclass(frozen=True)
class RefitReport:
    """What the refit did, on the rows it fitted (training rows only)."""

    rows: int
    loss_before: float
    loss_after: float
    cell_accuracy_before: float
    cell_accuracy_after: float
    support_cells: int | None  # cells that keep a probability (None: no support restriction)


def head_loss(head: GroundedReachHead, geometry: torch.Tensor, joints: torch.Tensor, cells: torch.Tensor):
    """The refit's loss: the expected joints' MSE plus the target cells' cross-entropy; and the logits."""
    pred, logits = head.outputs(geometry)
    assert logits is not None  # a cell head
    return ((pred - joints) ** 2).mean() + F.cross_entropy(logits, cells), logits


def refit_cell_mlp(
    head: GroundedReachHead,
    geometry: torch.Tensor,
    joints: torch.Tensor,
    cells: torch.Tensor,
    steps: int,
    batch: int,
    lr: float,
    seed: int,
) -> None:
    """Fit `head`'s MLP and its prior's width (in place) to rows of geometry features [N, F],
    normalised joints [N, 6] and cell indices [N]: AdamW, `steps` batches drawn with `seed`."""
    opt = torch.optim.AdamW([*head.mlp.parameters(), head.log_sigma], lr=lr)
    draw = torch.Generator().manual_seed(seed)
    was_training = head.training
    head.train()
    for _ in range(steps):
        idx = torch.randint(0, len(geometry), (batch,), generator=draw).to(geometry.device)
        loss, _ = head_loss(head, geometry[idx], joints[idx], cells[idx])
        opt.zero_grad()
        loss.backward()
        opt.step()
    head.train(was_training)


def restrict_to_support(head: GroundedReachHead, cells: torch.Tensor, n_cells: int) -> int:
    """Give the cells no row of `cells` targets no probability (their MLP output bias -1e4): a data
    prior from the training rows, so that a box off every block cannot send the arm to a cell no
    target ever stood in (the IK table's joints there lie outside the training range). Returns how
    many cells keep a probability."""
    seen = torch.bincount(cells, minlength=n_cells) > 0
    *_, last = head.mlp.children()
    if not isinstance(last, torch.nn.Linear):
        raise TypeError(f"the cell MLP ends in {type(last).__name__}, not the Linear layer of the cell logits")
    with torch.no_grad():
        last.bias.masked_fill_(~seen, -1.0e4)
    return int(seen.sum())


def refit_cell_head(
    head: GroundedReachHead, rows: dict, grid: tuple[int, int], params: RefitParams, seed: int
) -> RefitReport:
    """The phase on `rows` (ShardDataset.target_rows of the training split): the refit, then the
    support restriction where `params.support`; the loss and cell accuracy before and after."""
    device = head.log_sigma.device
    with torch.no_grad():
        geometry = head.geometry(rows["target_box"].to(device), rows["camera"].to(device))
    joints, cells = rows["joints"].to(device), cell_index(rows["target_cell"], grid).to(device)

    def measure() -> tuple[float, float]:
        with torch.no_grad():
            loss, logits = head_loss(head, geometry, joints, cells)
        return float(loss), float((logits.argmax(1) == cells).float().mean())

    loss_before, accuracy_before = measure()
    refit_cell_mlp(head, geometry, joints, cells, params.steps, params.batch, params.lr, seed)
    kept = restrict_to_support(head, cells, grid[0] * grid[0] * grid[1]) if params.support else None
    loss_after, accuracy_after = measure()
    return RefitReport(len(cells), loss_before, loss_after, accuracy_before, accuracy_after, kept)
