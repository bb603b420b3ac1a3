"""What the reader discarded, counted by kind and reason class in one line (the etr stage's log)."""

from __future__ import annotations

import re
from collections import Counter

from datagen.etr.treebank import Treebank


def reason_class(reason: str) -> str:
    """A discard reason without its particulars (ids, quoted values, comment text), for counts."""
    if reason.startswith("annotated as faulty in comments.xml"):
        return "annotated as faulty in comments.xml"
    reason = re.sub(r"'[^']*'|\"[^\"]*\"", "'...'", reason)
    return re.sub(r"-?\d+", "N", reason)


def discard_summary(tb: Treebank) -> str:
    """What was read and what was discarded, counted by kind and reason class, in one line."""
    kinds = ("layout", "scene", "command")
    kept = {"layout": len(tb.layouts), "scene": len(tb.scenes), "command": len(tb.commands)}
    by_kind = {k: Counter(reason_class(d.reason) for d in tb.discarded if d.kind == k) for k in kinds}
    count = lambda n, kind: f"{n} {kind}{'' if n == 1 else 's'}"
    read = ", ".join(count(kept[k] + sum(by_kind[k].values()), k) for k in kinds)
    parts = [
        f"{count(sum(c.values()), k)} ({'; '.join(f'{n} x {r}' for r, n in c.most_common())})"
        for k, c in by_kind.items()
        if c
    ]
    return f"read {read}; discarded " + (", ".join(parts) if parts else "nothing")
