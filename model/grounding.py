"""The grounded reach head (goes past the paper): the sentence attends over RetinaNet's anchors,
the attended box is lifted onto the board through the camera, and a small MLP maps that to the
joints.

    score_a = tower(P_l, sentence)[a]                  FiLM-conditioned conv tower per FPN level
            + w log sum_c q(c | sentence) p_a(c)        (class_prior) q: the class the sentence names,
                                                        p_a: the detector's class scores at anchor a
            (on_board, at inference: -inf at every anchor whose box centre's ray meets no block
              level's plane over the board's squares: no block can stand there)
    alpha   = softmax over every anchor of every level
    box     = sum_a alpha_a * box_a                     boxes: decoded regression outputs or anchors
              (decode 'mode': the box of the top anchor)
    geo     = ray through the box centre cut with the 8 block-level planes (board frame, cells),
              the box's metric size at each level, the camera centre   (camera=True)
            | the box in image coordinates                            (camera=False)
    joints  = sigmoid(MLP([geo, attended features]))       (feature_dim 0: geo alone)     reach 'regress'
    cells   = MLP(geo') - |hit_l - c_xy|^2 / 2 sigma^2     (reach 'cell', goes past the paper): logits
              over the squares x squares x levels grid cells; geo' adds the rays through the box's
              top and bottom centres, hit_l is the centre ray's cut with level l's plane (in cells)
            (+ level(attended features)[z], level_features: how high the target stands, read from the
              image; the box alone cannot tell a block on a block from one a cell further back)
            (+ sentence_level(sentence)[z], sentence_levels: what the sentence says of it, "the box
              on top of the brick" against "the box on the table"; sentence_levels_alone: those
              logits also learn the target's level on their own, a prior whose weight does not
              shrink where the level head is surer on the training cameras than on new ones)
    joints  = softmax(cells) @ IK table                    the IK table's normalised joints per cell, so
                                                            that a right cell gives the label exactly
            | IK table[argmax cells]                       (decode 'mode': the joints of one cell, which
                                                            the robot can reach; the mean of two cells
                                                            lies between them)

Loss: MSE on the joints (and, reach 'cell', the cross-entropy of the target's cell) plus the
grounding loss, -log of the attention mass on the anchors that match the target's box (the
shards' `target_box`), so the attention is supervised directly; with class_prior, the
cross-entropy of q against the target's class; with sentence_levels_alone, the cross-entropy of
the sentence's per-level logits alone against the target's level.
Replay (training only): the MLP also fits `replay_batch` (true target box, camera, joints, cell)
rows drawn from the last `replay` training samples seen, so that it learns the box-to-joints
geometry from many samples per step rather than from the batch's two.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import cast

import torch
from torch import Tensor, nn
from torch.nn import functional as F
from torchvision.ops import box_iou

from model.config import DECODES
from model.language import masked_mean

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
        reach: str = "regress",
        squares: int = 8,
        teacher_forcing: float = 0.5,
        replay: int = 0,
        replay_batch: int = 64,
        norm_layer: Callable[[int], nn.Module] | None = None,
        num_classes: int = 0,
        decode: str = "mean",
        on_board: bool = False,
        level_features: bool = False,
        block_levels: bool = False,
        sentence_levels: bool = False,
        sentence_levels_alone: bool = False,
    ):
        super().__init__()
        if decode not in DECODES:
            raise ValueError(f"decode {decode!r}: one of {DECODES}")
        self.decode = decode
        if on_board and not camera:
            raise ValueError("on_board casts the anchors' rays through the camera: it needs camera")
        self.on_board = bool(on_board)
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
        # training steps only (VisuomotorRetinaNet.set_training_precision): the tower's autocast dtype
        self.tower_autocast: torch.dtype | None = None
        self.feature = nn.Linear(in_channels, feature_dim) if feature_dim else None
        # class_prior (num_classes > 0): which class the sentence names, read against the detector's scores
        self.named_class = glorot_(nn.Linear(d_model, num_classes)) if num_classes else None
        self.prior_weight = nn.Parameter(torch.tensor(1.0)) if num_classes else None
        self.reach_mode, self.squares = reach, int(squares)
        n_cells = self.squares * self.squares * levels
        n_geo = levels * 4 + 3 + 4 if camera else 4
        if level_features and reach != "cell":
            raise ValueError("level_features add per-level logits to the cells: they need reach 'cell'")
        if block_levels and not level_features:
            raise ValueError("block_levels trains the level head of level_features: it needs level_features")
        self.block_levels = bool(block_levels)
        if sentence_levels and reach != "cell":
            raise ValueError("sentence_levels add per-level logits to the cells: they need reach 'cell'")
        if sentence_levels_alone and not sentence_levels:
            raise ValueError("sentence_levels_alone trains the sentence's per-level logits: it needs sentence_levels")
        self.sentence_levels_alone = bool(sentence_levels_alone)
        if reach == "cell":
            if not camera:
                raise ValueError("the cell head needs the camera")
            n_geo += levels * 4  # the rays through the box's top and bottom centres
        layers: list[nn.Module] = []
        width = n_geo + feature_dim
        for units in hidden:
            layers += [nn.Linear(width, units), nn.ReLU()]
            width = units
        if reach == "cell":
            layers += [nn.Linear(width, n_cells)]
        else:
            layers += [nn.Linear(width, joints), nn.Sigmoid()]
        self.mlp = glorot_(nn.Sequential(*layers))
        if reach == "cell":
            # the IK table (normalised joints per cell, grid order x, y, z): set by set_cell_joints
            self.register_buffer("cell_joints", torch.zeros(n_cells, joints))
            # the spread (in cells) of the geometric prior: a ray's hit near a cell's centre
            self.log_sigma = nn.Parameter(torch.tensor(0.4))  # 1.5 cells
            ij = torch.stack(torch.meshgrid(torch.arange(self.squares), torch.arange(self.squares), indexing="ij"), -1)
            centres = (ij.float() + 0.5).view(-1, 1, 2).expand(-1, levels, 2).reshape(-1, 2)  # [cells, 2]
            self.register_buffer("cell_centres", centres, persistent=False)
        # level_features: per-level logits from the attended features (zero at the start: the
        # geometry's prior alone); trained through the cells' cross-entropy on real samples only
        self.level: nn.Module | None = None
        if level_features:
            self.level = glorot_(nn.Sequential(nn.Linear(in_channels, 64), nn.ReLU(), nn.Linear(64, levels)))
            last = cast(nn.Linear, cast(nn.Sequential, self.level)[-1])
            nn.init.zeros_(last.weight)
        glorot_(self.sentence)
        if self.feature is not None:
            glorot_(self.feature)
        # sentence_levels: per-level logits from the sentence vector (zero at the start); built last and
        # only where set, so that a head without them draws the same initial weights as before
        self.sentence_level: nn.Linear | None = None
        if sentence_levels:
            self.sentence_level = nn.Linear(d_model, levels)
            nn.init.zeros_(self.sentence_level.weight)
            nn.init.zeros_(self.sentence_level.bias)

    def sentence_vector(self, encoding: Tensor, mask: Tensor) -> Tensor:
        """The sentence [B, d_model]: the masked mean of its token encodings, projected."""
        return torch.tanh(self.sentence(masked_mean(encoding, mask)))

    def named_class_logits(self, encoding: Tensor, mask: Tensor) -> Tensor:
        """Logits [B, classes] of the class the sentence names (class_prior)."""
        if self.named_class is None:
            raise ValueError("named_class_logits: this head has no class prior")
        return self.named_class(self.sentence_vector(encoding, mask))

    def sentence_level_logits(self, encoding: Tensor, mask: Tensor) -> Tensor:
        """Per-level logits [B, levels] of the target from the sentence alone (sentence_levels)."""
        if self.sentence_level is None:
            raise ValueError("sentence_level_logits: this head has no sentence levels (sentence_levels)")
        return self.sentence_level(self.sentence_vector(encoding, mask))

    def class_prior(self, s: Tensor, class_logits: Tensor) -> Tensor:
        """w log sum_c q(c | s) p_a(c) [B, N]: the detector's (detached) score at every anchor for
        the class the sentence names."""
        assert self.named_class is not None and self.prior_weight is not None  # the caller checks
        q = self.named_class(s).softmax(1)
        p = torch.sigmoid(class_logits.detach().to(q.dtype))
        return self.prior_weight * torch.log(torch.einsum("bnc,bc->bn", p, q) + 1e-4)

    def attend(
        self,
        features: list[Tensor],
        s: Tensor,
        class_logits: Tensor | None = None,
        allowed: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, list[Tensor]]:
        """Grounding logits [B, N] over all anchors, the attended features [B, C] and the tower's
        hidden map of each level [B, C, H, W]; s: the sentence vector; class_logits [B, N, classes]:
        the detector's, for the class prior; allowed [B, N]: the anchors that may be attended (the
        others get the lowest logit)."""
        logits, hidden = [], []
        for f, stride in zip(features, self.strides):
            with self.tower_precision(f.device.type):
                lg, x = self.tower(f, s, self.input_size, stride)
            logits.append(lg.to(f.dtype))  # the features' dtype (no copy where the tower kept it)
            hidden.append(x.to(f.dtype))
        logits_all = torch.cat(logits, 1)
        if self.named_class is not None:
            if class_logits is None:
                raise ValueError("this head reads the detector's class scores (class_prior): pass class_logits")
            logits_all = logits_all + self.class_prior(s, class_logits)
        if allowed is not None:
            logits_all = logits_all.masked_fill(~allowed, torch.finfo(logits_all.dtype).min)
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
        return logits_all, cast(Tensor, out), hidden  # out is a Tensor: the features hold at least one level

    def tower_precision(self, device_type: str) -> contextlib.AbstractContextManager:
        """Autocast to `tower_autocast` in training (evaluation and prediction: float32)."""
        if not self.training or self.tower_autocast is None:
            return contextlib.nullcontext()
        return torch.autocast(device_type, dtype=self.tower_autocast)

    def _rays(self, camera: Tensor) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        """fx, fy, cx, cy [B] and the camera centre [B, 3] and R^T [B, 3, 3] in the board frame."""
        fx, fy, ccx, ccy = camera[:, 0], camera[:, 1], camera[:, 2], camera[:, 3]
        R = camera[:, 4:13].view(-1, 3, 3)
        t = camera[:, 13:16]
        Rt = R.transpose(1, 2)
        centre = -(Rt @ t[..., None])[..., 0]  # camera centre, board frame (m)
        return torch.stack([fx, fy, ccx, ccy], 1), centre, Rt, t

    def _hits(self, u: Tensor, v: Tensor, camera: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The ray through stored-image pixel (u, v) cut with the level planes: x, y [B, levels]
        in board squares / levels (0..1 on the board) and the camera depth there."""
        f, centre, Rt, _ = self._rays(camera)
        d_cam = torch.stack([(u - f[:, 2]) / f[:, 0], (v - f[:, 3]) / f[:, 1], torch.ones_like(u)], 1)
        ray = (Rt @ d_cam[..., None])[..., 0]  # direction with unit camera depth
        z = (torch.arange(self.levels, device=u.device, dtype=u.dtype) + 0.5) * self.block_size
        dz = torch.where(ray[:, 2:3].abs() < 1e-6, torch.full_like(ray[:, 2:3], -1e-6), ray[:, 2:3])
        depth = ((z[None] - centre[:, 2:3]) / dz).clamp(0.0, 5.0)  # [B, levels]: camera depth at each plane
        px = (centre[:, :1] + depth * ray[:, :1]) / self.square_size / self.levels
        py = (centre[:, 1:2] + depth * ray[:, 1:2]) / self.square_size / self.levels
        return px, py, depth

    def _stored_scale(self) -> tuple[float, float]:
        """Stored-image pixels per input pixel (x, y): the camera's K holds in the stored image."""
        return self.image_size[0] / self.input_size[0], self.image_size[1] / self.input_size[1]

    def _stored(self, x: Tensor, y: Tensor) -> tuple[Tensor, Tensor]:
        """Input pixels (x, y) as stored-image pixels (u, v), where the camera's K holds."""
        sx, sy = self._stored_scale()
        return x * sx, y * sy

    def over_board(self, boxes: Tensor, camera: Tensor) -> Tensor:
        """Whether each box [B, N, 4] (input pixels) could be a block's: the ray through its centre
        meets some block level's plane (a block centre's height) over the board's squares [B, N]."""
        b, n, _ = boxes.shape
        u, v = self._stored((boxes[..., 0] + boxes[..., 2]) / 2, (boxes[..., 1] + boxes[..., 3]) / 2)
        px, py, _ = self._hits(u.reshape(-1), v.reshape(-1), camera.repeat_interleave(n, 0))  # 0..1 on the board
        inside = (px >= 0) & (px <= 1) & (py >= 0) & (py <= 1)
        return inside.any(1).view(b, n)

    def geometry(self, box: Tensor, camera: Tensor | None) -> Tensor:
        """Features of the attended box [B, 4] (x1 y1 x2 y2, input pixels)."""
        sx, sy = self._stored_scale()
        cx, cy = (box[:, 0] + box[:, 2]) / 2, (box[:, 1] + box[:, 3]) / 2
        bw, bh = (box[:, 2] - box[:, 0]).clamp(min=0), (box[:, 3] - box[:, 1]).clamp(min=0)
        plain = torch.stack(
            [cx / self.input_size[0], cy / self.input_size[1], bw / self.input_size[0], bh / self.input_size[1]], 1
        )
        if not self.camera:
            return plain
        if camera is None:
            raise ValueError("this model takes the camera (fx, fy, cx, cy, R, t) of every image")
        fx, fy = camera[:, 0], camera[:, 1]
        u, v = self._stored(cx, cy)
        px, py, depth = self._hits(u, v, camera)
        centre = self._rays(camera)[1]
        mw = bw[:, None] * sx * depth / fx[:, None] / self.block_size
        mh = bh[:, None] * sy * depth / fy[:, None] / self.block_size
        per_level = torch.stack([px, py, mw, mh], 2).flatten(1)
        parts = [per_level, centre / 0.5, plain]
        if self.reach_mode == "cell":
            for edge in (box[:, 1], box[:, 3]):  # top and bottom centre of the box
                ex, ey, _ = self._hits(u, edge * sy, camera)
                parts.append(torch.stack([ex, ey], 2).flatten(1))
        return torch.cat(parts, 1)

    def set_cell_joints(self, table: Tensor) -> None:
        """The IK table: normalised joints [cells, joints] in grid order (x, y, z)."""
        if self.reach_mode != "cell":
            raise ValueError("set_cell_joints: this head regresses the joints")
        current = cast(Tensor, self.cell_joints)
        if tuple(table.shape) != tuple(current.shape):
            raise ValueError(f"cell table of shape {tuple(table.shape)}, expected {tuple(current.shape)}")
        current.copy_(table.to(current))

    def cell_logits(self, x: Tensor, level_logits: Tensor | None = None) -> Tensor:
        """Logits over the grid cells [B, cells] from the geometry features (reach 'cell'), plus
        level_logits [B, levels] at every cell of that level where given."""
        n = self.levels
        px, py = x[:, 0 : 4 * n : 4], x[:, 1 : 4 * n : 4]  # centre ray's hits, 0..1 on the board
        hit = torch.stack([px, py], 2) * self.levels  # [B, levels, 2] in cells (px is x / (square * levels))
        # every cell (x, y, z) against the hit at its own level z
        hit_cells = hit[:, None].expand(-1, self.squares * self.squares, -1, -1).reshape(x.shape[0], -1, 2)
        # squared distance, capped at 4 cells: far cells all get the same penalty (bounded loss)
        d2 = ((hit_cells - cast(Tensor, self.cell_centres)[None]) ** 2).sum(-1).clamp(max=16.0)
        logits = self.mlp(x) - d2 / (2 * torch.exp(2 * self.log_sigma))
        if level_logits is None:
            return logits
        # grid order (x, y, z): z varies fastest, so [B, cells] is [B, squares^2, levels]
        return (logits.view(x.shape[0], -1, n) + level_logits[:, None, :].to(logits.dtype)).flatten(1)

    def outputs(self, x: Tensor, level_logits: Tensor | None = None) -> tuple[Tensor, Tensor | None]:
        """(normalised joints, cell logits or None) from the features of the MLP (and, reach
        'cell', the per-level logits of level_features)."""
        if self.reach_mode != "cell":
            return self.mlp(x), None
        cells = self.cell_logits(x, level_logits)
        table = cast(Tensor, self.cell_joints)
        if self.decode == "mode" and not self.training:
            return table[cells.argmax(1)], cells
        return cells.softmax(1) @ table, cells

    def forward(
        self,
        features: list[Tensor],
        encoding: Tensor,
        mask: Tensor,
        boxes: Tensor,
        camera: Tensor | None = None,
        target_boxes: Tensor | None = None,
        class_logits: Tensor | None = None,
    ) -> tuple[Tensor, Tensor, Tensor | None, list[Tensor]]:
        """(normalised joints [B, joints], grounding logits [B, N], cell logits [B, cells] or None,
        the grounding tower's hidden maps per level); boxes [B, N, 4] per anchor.

        Training with target_boxes: each sample's attended box is replaced by its true target box
        with probability `teacher_forcing`, so that the joints MLP learns the geometry from clean
        boxes while the attention is still learning where the target is."""
        s = self.sentence_vector(encoding, mask)
        allowed = None
        if self.on_board and not self.training:
            if camera is None:
                raise ValueError("on_board: this head takes the camera of every image")
            # the named block stands on the board: the anchors off it are no candidates, so that a
            # distractor beside the board cannot be attended; in training every anchor stays in the
            # softmax, so that the grounding loss still teaches the tower to tell a block from a toy
            allowed = self.over_board(boxes, camera)
        logits, feats, hidden = self.attend(features, s, class_logits, allowed)
        if self.decode == "mode" and not self.training:
            box = boxes[torch.arange(len(boxes), device=boxes.device), logits.argmax(1)]
        else:
            box = torch.einsum("bn,bnk->bk", logits.softmax(1), boxes)
        if self.training and target_boxes is not None and self.teacher_forcing > 0:
            forced = torch.rand(box.shape[0], device=box.device) < self.teacher_forcing
            box = torch.where(forced[:, None], target_boxes.to(box.dtype), box)
        x = self.geometry(box, camera)
        if self.feature is not None:
            x = torch.cat([x, self.feature(feats)], 1)
        joints, cells = self.outputs(x, self.level_logits(feats, s))
        return joints, logits, cells, hidden

    def level_logits(self, feats: Tensor, s: Tensor) -> Tensor | None:
        """Per-level logits [B, levels] of the target: the level head's on the attended features
        (level_features) plus the sentence's (sentence_levels); None with neither."""
        out = self.level(feats) if self.level is not None else None
        if self.sentence_level is not None:
            said = self.sentence_level(s)
            out = said if out is None else out + said
        return out

    def block_level_loss(self, hidden: list[Tensor], matched: list[Tensor], levels: list[Tensor]) -> Tensor:
        """Cross-entropy of the level of every block (block_levels): the level head read at each
        anchor the detector's matcher gives a block (matched: anchor -> box index, < 0 none), on the
        tower's hidden vector at that anchor's location; levels: each image's block levels [M]."""
        if self.level is None:
            raise ValueError("block_level_loss: this head has no level head (level_features)")
        a = self.tower.num_anchors
        # [B, N, levels] in torchvision's anchor order (level, h, w, a): a location's anchors share it
        logits = torch.cat([self.level(x.flatten(2).transpose(1, 2)).repeat_interleave(a, 1) for x in hidden], 1)
        total, count = logits.new_zeros(()), 0
        for lg, m, lv in zip(logits, matched, levels):
            fg = torch.where(m >= 0)[0]
            if fg.numel():
                total = total + F.cross_entropy(lg[fg], lv.to(lg.device)[m[fg]], reduction="sum")
                count += int(fg.numel())
        return total / max(1, count)

    def replay_loss(
        self, target_boxes: Tensor, camera: Tensor | None, joints: Tensor, cells: Tensor | None = None
    ) -> Tensor | None:
        """Remember this batch's (true box, camera, joints, cell); MSE of the MLP (reach 'cell':
        plus the cells' cross-entropy) on `replay_batch` rows drawn from the memory (None when
        replay is off)."""
        if not self.replay:
            return None
        cam = camera if camera is not None else torch.zeros(len(joints), 16, device=joints.device)
        cell = cells if cells is not None else torch.zeros(len(joints), device=joints.device)
        rows = torch.cat(
            [target_boxes.detach().float(), cam.detach().float(), joints.detach().float(), cell[:, None].float()], 1
        )
        self._memory.append(rows)
        memory = torch.cat(self._memory)[-self.replay :]
        self._memory = [memory]
        pick = torch.randint(0, len(memory), (self.replay_batch,), device=memory.device)
        m = memory[pick]
        pred, logits = self.outputs(self.geometry(m[:, :4], m[:, 4:20] if camera is not None else None))
        loss = F.mse_loss(pred, m[:, 20:-1])
        if logits is not None:
            loss = loss + F.cross_entropy(logits, m[:, -1].long())
        return loss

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
    def cell_loss(cell_logits: Tensor, cells: Tensor) -> Tensor:
        """Cross-entropy of the target's cell index (x * squares * levels + y * levels + z)."""
        return F.cross_entropy(cell_logits, cells)

    def sentence_level_loss(self, level_logits: Tensor, cells: Tensor) -> Tensor:
        """Cross-entropy of the sentence's per-level logits alone (sentence_level_logits) against the
        level of the target's cell (grid order x, y, z: z = cell mod levels)."""
        return F.cross_entropy(level_logits, cells % self.levels)

    @staticmethod
    def named_class_loss(named_logits: Tensor, labels: Tensor) -> Tensor:
        """Cross-entropy of the class the sentence names against the target's class (class_prior)."""
        return F.cross_entropy(named_logits, labels)

    @staticmethod
    def compute_loss(joints_pred: Tensor, joints_true: Tensor) -> Tensor:
        return F.mse_loss(joints_pred, joints_true.to(joints_pred.dtype))
