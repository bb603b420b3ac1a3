"""Schema of params.yaml `shards`: file and row-group sizes, order, filtering, codec."""

from __future__ import annotations

from core.params import Bool, Choice, Float, Int, Section, Spec

SECTION: dict[str, Spec] = {
    "shards": Section(
        {
            "rows_per_file": Int(lo=1),
            "row_group_size": Int(lo=1),  # <= rows_per_file: checked by pipeline.shards
            "shuffle": Bool(),
            "min_target_visible": Float(lo=0, hi=1),
            "compression": Choice(("zstd", "snappy", "gzip", "brotli", "lz4", "none")),
        }
    )
}
