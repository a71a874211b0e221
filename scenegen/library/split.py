"""The fixed split of the furniture library into train, validation and test instances.

An instance is (class, style, seed). Every style takes part in every split; the splits
differ by seed range, so a model is validated and tested on object instances (shapes and
proportions) it never saw in training:

| split | seeds |
|---|---|
| train | 0 - 7999 |
| val | 8000 - 8999 |
| test | 9000 - 9999 |

The ranges are part of the data contract: change them only with a note in docs/objects.md,
since models trained on one split definition are not comparable with another.
"""
from __future__ import annotations

from itertools import islice

from scenegen.library.chairs import CHAIR_STYLES
from scenegen.library.tables import TABLE_STYLES

SPLITS: dict[str, range] = {
    "train": range(0, 8000),
    "val": range(8000, 9000),
    "test": range(9000, 10000),
}
STYLES: dict[str, dict] = {"chair": CHAIR_STYLES, "table": TABLE_STYLES}


def split_of_seed(seed: int) -> str:
    """The split a seed belongs to; ValueError outside every range."""
    for name, seeds in SPLITS.items():
        if seed in seeds:
            return name
    raise ValueError(f"seed {seed} is outside every split ({', '.join(f'{k} {v.start}-{v.stop - 1}' for k, v in SPLITS.items())})")


def styles_of(cls: str | None = None, style: str | None = None) -> list[tuple[str, str]]:
    """(class, style) pairs selected by an optional class and style name, in a fixed order."""
    if cls is not None and cls not in STYLES:
        raise ValueError(f"unknown class {cls!r}; expected one of {tuple(STYLES)}")
    pairs = [(c, s) for c in STYLES for s in STYLES[c] if cls in (None, c) and style in (None, s)]
    if not pairs:
        known = sorted(s for c in STYLES for s in STYLES[c] if cls in (None, c))
        raise ValueError(f"unknown style {style!r} for class {cls or 'any'}; expected one of {known}")
    return pairs


def list_split(split: str, cls: str | None = None, style: str | None = None,
               count: int | None = None) -> list[tuple[str, str, int]]:
    """The instances (class, style, seed) of a split, interleaved over the selected styles.

    Instance i uses style i mod S and the (i // S)-th seed of the split, so any prefix of the
    list covers the styles evenly. count=None gives the whole split.
    """
    if split not in SPLITS:
        raise ValueError(f"unknown split {split!r}; expected one of {tuple(SPLITS)}")
    pairs = styles_of(cls, style)
    seeds = SPLITS[split]
    total = len(seeds) * len(pairs)
    gen = ((*pairs[i % len(pairs)], seeds[i // len(pairs)]) for i in range(total))
    return list(islice(gen, count if count is not None else total))
