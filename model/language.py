"""The language encoder: token ids -> one vector per token, by a Transformer encoder."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from model.config import PADDINGS


def masked_mean(encoding: Tensor, mask: Tensor) -> Tensor:
    """The mean [B, d_model] of each sentence's token encodings [B, L, d_model] where mask [B, L] holds."""
    m = mask[..., None].to(encoding.dtype)
    return (encoding * m).sum(1) / m.sum(1).clamp(min=1)


class LanguageEncoder(nn.Module):
    """Token + learned position embeddings through `torch.nn.TransformerEncoder`.

    Input ids are padded with 0 to at most `max_tokens`; `mask` is True at real tokens. The
    output is `[B, max_tokens, d_model]`, zero at padding positions, so that the visuomotor
    head's dense layer always sees the same width whatever the sentence length. With `padding`
    'longest' it is `[B, L, d_model]`, L the batch's longest sentence: the same encodings of the
    real tokens (the padding is masked out of the attention), for a head that pools the tokens
    (the grounded head's masked mean); the CPU profile's sentences have ~10 of the 64 tokens.
    """

    def __init__(
        self,
        vocab_size: int,
        max_tokens: int,
        d_model: int = 128,
        heads: int = 4,
        layers: int = 2,
        ff_dim: int = 256,
        dropout: float = 0.1,
        padding: str = "fixed",
    ):
        super().__init__()
        if padding not in PADDINGS:
            raise ValueError(f"padding {padding!r}: expected one of {PADDINGS}")
        self.max_tokens, self.padding = max_tokens, padding
        self.d_model = d_model
        self.embed = nn.Embedding(vocab_size, d_model, padding_idx=0)
        self.position = nn.Embedding(max_tokens, d_model)
        layer = nn.TransformerEncoderLayer(d_model, heads, ff_dim, dropout, batch_first=True)
        # enable_nested_tensor=False: the padded output shape must not depend on the batch.
        self.encoder = nn.TransformerEncoder(layer, layers, enable_nested_tensor=False)

    def pad(self, tokens: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Right-pad ids and mask to max_tokens (padding 'longest': cut them to the longest
        sentence); a sentence longer than max_tokens is an error, not truncated."""
        if tokens.dim() != 2 or tokens.shape != mask.shape:
            raise ValueError(f"tokens {tuple(tokens.shape)} and mask {tuple(mask.shape)}: expected equal [B, L]")
        lengths = mask.sum(1)
        if (lengths == 0).any():
            raise ValueError("a sentence has no tokens")
        if int(lengths.max()) > self.max_tokens:
            raise ValueError(
                f"a sentence has {int(lengths.max())} tokens; the model takes at most max_tokens={self.max_tokens}"
            )
        width = int(lengths.max()) if self.padding == "longest" else self.max_tokens
        tokens, mask = tokens[:, :width], mask[:, :width]
        extra = width - tokens.shape[1]
        if extra:
            tokens = nn.functional.pad(tokens, (0, extra), value=0)
            mask = nn.functional.pad(mask, (0, extra), value=False)
        return tokens, mask

    def forward(self, tokens: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """(encoding [B, W, d_model] zeroed at padding, padded mask [B, W]); W = max_tokens, or
        the longest sentence's tokens (padding 'longest')."""
        tokens, mask = self.pad(tokens, mask.bool())
        pos = torch.arange(tokens.shape[1], device=tokens.device)
        x = self.embed(tokens) + self.position(pos)[None]
        x = self.encoder(x, src_key_padding_mask=~mask)
        return x * mask[..., None], mask
