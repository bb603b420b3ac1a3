"""The grounded reach head (goes past the paper): the sentence attends over RetinaNet's anchors,
the attended box is lifted onto the board through the camera, and a small MLP maps that to the
joints.

    score_a = tower(P_l, sentence)[a]                  FiLM-conditioned conv tower per FPN level
    alpha   = softmax over every anchor of every level
    box     = sum_a alpha_a * box_a                     boxes: decoded regression outputs or anchors
    geo     = ray through the box centre cut with the 8 block-level planes (board frame, cells),
              the box's metric size at each level, the camera centre   (camera=True)
            | the box in image coordinates                            (camera=False)
    joints  = sigmoid(MLP([geo, attended features]))       (feature_dim 0: geo alone)

Loss: MSE on the joints plus the grounding loss, -log of the attention mass on the anchors that
match the target's box (the shards' `target_box`), so the attention is supervised directly.
Replay (training only): the MLP also fits `replay_batch` (true target box, camera, joints)
triples drawn from the last `replay` training samples seen, so that it learns the box-to-joints
geometry from many samples per step rather than from the batch's two.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torchvision.ops import box_iou

CAMERA_FEATURES = 16  # fx, fy, cx, cy, R (board -> camera, row-major), t: model.data.camera_vector


def glorot_(module: nn.Module) -> nn.Module:
    """Glorot-uniform weights, zero biases for every Linear (the original Keras code's init)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            nn.init.zeros_(m.bias)
    return module


class FiLM(nn.Module):
    """Per-channel scale and shift of a feature map from the sentence vector (scale starts at 1)."""

    def __init__(self, d_model: int, channels: int):
        super().__init__()
        self.proj = nn.Linear(d_model, 2 * channels)
        nn.init.zeros_(self.proj.weight)
        nn.init.zeros_(self.proj.bias)

    def forward(self, x: Tensor, s: Tensor) -> Tensor:
        gamma, beta = self.proj(s).chunk(2, dim=1)
        return x * (1 + gamma[..., None, None]) + beta[..., None, None]


class GroundingTower(nn.Module):
    """Conv tower over one FPN level with position channels, conditioned on the sentence (FiLM):
    one grounding logit per anchor (the tower's own plus the scaled dot product of a per-anchor
    embedding with the sentence's query) and the hidden map the attended features are read from."""

    def __init__(
        self,
        in_channels: int,
        num_anchors: int,
        d_model: int,
        layers: int = 2,
        norm_layer: Callable[[int], nn.Module] | None = None,
        embed_dim: int = 32,
    ):
        super().__init__()
        self.embed_dim = embed_dim
        self.embed = nn.Conv2d(in_channels, num_anchors * embed_dim, 1)
        self.query = nn.Linear(d_model, embed_dim)
        self.convs = nn.ModuleList()
        self.norms = nn.ModuleList()
        self.films = nn.ModuleList()
        for i in range(layers):
            self.convs.append(nn.Conv2d(in_channels + (2 if i == 0 else 0), in_channels, 3, padding=1))
            self.norms.append(norm_layer(in_channels) if norm_layer else nn.Identity())
            self.films.append(FiLM(d_model, in_channels))
        self.logits = nn.Conv2d(in_channels, num_anchors, 1)
        for c in self.convs:
            conv = cast(nn.Conv2d, c)  # the ModuleList holds the Conv2d appended above
            nn.init.normal_(conv.weight, std=0.01)
            nn.init.zeros_(cast(Tensor, conv.bias))  # Conv2d's default bias=True
        nn.init.normal_(self.logits.weight, std=0.01)
        nn.init.zeros_(cast(Tensor, self.logits.bias))
        self.num_anchors = num_anchors

    def forward(self, f: Tensor, s: Tensor, image_wh: tuple[float, float], stride: float) -> tuple[Tensor, Tensor]:
        b, _, h, w = f.shape
        ys = ((torch.arange(h, device=f.device, dtype=f.dtype) + 0.5) * stride / image_wh[1]) * 2 - 1
        xs = ((torch.arange(w, device=f.device, dtype=f.dtype) + 0.5) * stride / image_wh[0]) * 2 - 1
        pos = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), 0).expand(b, 2, h, w)
        x = torch.cat([f, pos], 1)
        for conv, norm, film in zip(self.convs, self.norms, self.films):
            x = F.relu(film(norm(conv(x)), s))
        logits = self.logits(x)  # [B, A, H, W] -> torchvision's anchor order (h, w, a)
        emb = self.embed(x).view(b, self.num_anchors, self.embed_dim, h, w)
        dot = torch.einsum("baehw,be->bahw", emb, self.query(s)) / self.embed_dim**0.5
        return (logits + dot).permute(0, 2, 3, 1).reshape(b, -1), x


class GroundedReachHead(nn.Module):
    """Sentence-conditioned attention over the anchors -> attended box (+ camera) -> joints."""

    def __init__(
        self,
        in_channels: int,
        num_anchors: int,
        d_model: int,
        input_size: tuple[int, int],
        image_size: tuple[int, int],
        strides: tuple[int, ...] = (8, 16, 32, 64, 128),
        hidden: tuple[int, ...] = (256, 256),
        joints: int = 6,
        camera: bool = True,
        tower_layers: int = 2,
        feature_dim: int = 0,
        square_size: float = 0.03,
        block_size: float = 0.026,
        levels: int = 8,
        teacher_forcing: float = 0.5,
        replay: int = 0,
        replay_batch: int = 64,
        norm_layer: Callable[[int], nn.Module] | None = None,
    ):
        super().__init__()
        if replay and feature_dim:
            raise ValueError("replay fits the MLP on stored boxes: it needs feature_dim 0")
        self.teacher_forcing = float(teacher_forcing)
        self.replay, self.replay_batch = int(replay), int(replay_batch)
        self._memory: list[Tensor] = []  # (box, camera, joints) rows of recent training samples
        self.input_size, self.image_size = tuple(input_size), tuple(image_size)
        self.strides = tuple(strides)
        self.camera, self.square_size, self.block_size, self.levels = camera, square_size, block_size, levels
        self.sentence = nn.Linear(d_model, d_model)
        self.tower = GroundingTower(in_channels, num_anchors, d_model, tower_layers, norm_layer)
        self.feature = nn.Linear(in_channels, feature_dim) if feature_dim else None
        n_geo = levels * 4 + 3 + 4 if camera else 4
        layers: list[nn.Module] = []
        width = n_geo + feature_dim
        for units in hidden:
            layers += [nn.Linear(width, units), nn.ReLU()]
            width = units
        layers += [nn.Linear(width, joints), nn.Sigmoid()]
        self.mlp = glorot_(nn.Sequential(*layers))
        glorot_(self.sentence)
        if self.feature is not None:
            glorot_(self.feature)

    def attend(self, features: list[Tensor], encoding: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Grounding logits [B, N] over all anchors and the attended features [B, C]."""
        m = mask[..., None].to(encoding.dtype)
        s = torch.tanh(self.sentence((encoding * m).sum(1) / m.sum(1).clamp(min=1)))
        logits, hidden = [], []
        for f, stride in zip(features, self.strides):
            lg, x = self.tower(f, s, self.input_size, stride)
            logits.append(lg)
            hidden.append(x)
        logits_all = torch.cat(logits, 1)
        alpha = logits_all.softmax(1)
        # attended features: each location's hidden vector weighted by its anchors' attention
        out: Tensor | int = 0
        i0 = 0
        a = self.tower.num_anchors
        for x in hidden:
            b, c, h, w = x.shape
            n = h * w * a
            wloc = alpha[:, i0 : i0 + n].view(b, h * w, a).sum(2)  # [B, HW]
            out = out + torch.einsum("bl,bcl->bc", wloc, x.flatten(2))
            i0 += n
        return logits_all, cast(Tensor, out)  # a Tensor: the features hold at least one level

    def geometry(self, box: Tensor, camera: Tensor | None) -> Tensor:
        """Features of the attended box [B, 4] (x1 y1 x2 y2, input pixels)."""
        sx = self.image_size[0] / self.input_size[0]
        sy = self.image_size[1] / self.input_size[1]
        cx, cy = (box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2
        bw, bh = (box[:, 2] - box[:, 0]).clamp(min=0), (box[:, 3] - box[:, 1]).clamp(min=0)
        plain = torch.stack(
            [cx / self.input_size[0], cy / self.input_size[1], bw / self.input_size[0], bh / self.input_size[1]], 1
        )
        if not self.camera:
            return plain
        if camera is None:
            raise ValueError("this model takes the camera (fx, fy, cx, cy, R, t) of every image")
        fx, fy, ccx, ccy = camera[:, 0], camera[:, 1], camera[:, 2], camera[:, 3]
        R = camera[:, 4:13].view(-1, 3, 3)
        t = camera[:, 13:16]
        u, v = cx * sx, cy * sy  # stored-image pixels, where K holds
        d_cam = torch.stack([(u - ccx) / fx, (v - ccy) / fy, torch.ones_like(u)], 1)
        Rt = R.transpose(1, 2)
        centre = -(Rt @ t[..., None])[..., 0]  # camera centre, board frame (m)
        ray = (Rt @ d_cam[..., None])[..., 0]  # direction with unit camera depth
        z = (torch.arange(self.levels, device=box.device, dtype=box.dtype) + 0.5) * self.block_size
        dz = torch.where(ray[:, 2:3].abs() < 1e-6, torch.full_like(ray[:, 2:3], -1e-6), ray[:, 2:3])
        depth = ((z[None] - centre[:, 2:3]) / dz).clamp(0.0, 5.0)  # [B, levels]: camera depth at each plane
        px = (centre[:, :1] + depth * ray[:, :1]) / self.square_size / self.levels
        py = (centre[:, 1:2] + depth * ray[:, 1:2]) / self.square_size / self.levels
        mw = bw[:, None] * sx * depth / fx[:, None] / self.block_size
        mh = bh[:, None] * sy * depth / fy[:, None] / self.block_size
        per_level = torch.stack([px, py, mw, mh], 2).flatten(1)
        return torch.cat([per_level, centre / 0.5, plain], 1)

    def forward(
        self,
        features: list[Tensor],
        encoding: Tensor,
        mask: Tensor,
        boxes: Tensor,
        camera: Tensor | None = None,
        target_boxes: Tensor | None = None,
    ) -> tuple[Tensor, Tensor]:
        """(normalised joints [B, joints], grounding logits [B, N]); boxes [B, N, 4] per anchor.

        Training with target_boxes: each sample's attended box is replaced by its true target box
        with probability `teacher_forcing`, so that the joints MLP learns the geometry from clean
        boxes while the attention is still learning where the target is."""
        logits, feats = self.attend(features, encoding, mask)
        alpha = logits.softmax(1)
        box = torch.einsum("bn,bnk->bk", alpha, boxes)
        if self.training and target_boxes is not None and self.teacher_forcing > 0:
            forced = torch.rand(box.shape[0], device=box.device) < self.teacher_forcing
            box = torch.where(forced[:, None], target_boxes.to(box.dtype), box)
        x = self.geometry(box, camera)
        if self.feature is not None:
            x = torch.cat([x, self.feature(feats)], 1)
        return self.mlp(x), logits

    def replay_loss(self, target_boxes: Tensor, camera: Tensor | None, joints: Tensor) -> Tensor | None:
        """Remember this batch's (true box, camera, joints); MSE of the MLP on `replay_batch` rows
        drawn from the memory (None when replay is off)."""
        if not self.replay:
            return None
        cam = camera if camera is not None else torch.zeros(len(joints), 16, device=joints.device)
        rows = torch.cat([target_boxes.detach().float(), cam.detach().float(), joints.detach().float()], 1)
        self._memory.append(rows)
        memory = torch.cat(self._memory)[-self.replay :]
        self._memory = [memory]
        pick = torch.randint(0, len(memory), (self.replay_batch,), device=memory.device)
        m = memory[pick]
        pred = self.mlp(self.geometry(m[:, :4], m[:, 4:20] if camera is not None else None))
        return F.mse_loss(pred, m[:, 20:])

    @staticmethod
    def grounding_loss(logits: Tensor, anchors: list[Tensor], target_boxes: Tensor, iou: float = 0.4) -> Tensor:
        """-log(attention mass on the anchors whose IoU with the target box >= iou, or on the
        best-matching anchor where none reaches it), mean over the batch."""
        losses = []
        for lg, a, tb in zip(logits, anchors, target_boxes):
            overlap = box_iou(tb[None].to(a.dtype), a)[0]
            pos = overlap >= iou
            if not bool(pos.any()):
                pos = overlap >= overlap.max()
            losses.append(torch.logsumexp(lg, 0) - torch.logsumexp(lg[pos], 0))
        return torch.stack(losses).mean()

    @staticmethod
    def compute_loss(joints_pred: Tensor, joints_true: Tensor) -> Tensor:
        return F.mse_loss(joints_pred, joints_true.to(joints_pred.dtype))
