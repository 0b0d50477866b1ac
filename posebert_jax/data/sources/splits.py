"""Split planning: cutting clips in time into train | gap | val | gap | test parts (pure data)."""
from __future__ import annotations

import math

__all__ = ["LAFAN_GAP", "LAFAN_TEST2_VAL_FRACTION", "temporal_split", "lafan_test2_parts",
           "lafan_split_plan", "carve"]

LAFAN_GAP = 64
# The share of test2.bvh cut into validation (just before its test part). test.bvh's last 10%
# alone (655 frames) was too small and too slow to tune on: baselines and refine's thresholds
# chosen there lost on test (README, "Refining your own files"); the cost is 394 of the
# 9,226 training frames.
LAFAN_TEST2_VAL_FRACTION = 0.1


def temporal_split(n: int, *, val_fraction: float = 0.0, test_fraction: float = 0.0,
                   gap: int = LAFAN_GAP) -> list[tuple[str, int, int]]:
    """Cut frames [0, n) of one clip into consecutive train | val | test parts.

    train = [0, floor(n (1 - val - test))); each later part starts ``gap`` frames after the end
    of the previous one and ends at its fraction's boundary (val ends at floor(n (1 - test)),
    test at n), so the gap is taken from the later part. Parts with fraction 0 are omitted.
    Returns [(split, start, end)]. Raises ValueError when a part would be empty.
    """
    if not (0 <= val_fraction < 1 and 0 <= test_fraction < 1 and val_fraction + test_fraction < 1):
        raise ValueError(f"temporal_split: bad fractions val={val_fraction}, test={test_fraction}")
    if gap < 0:
        raise ValueError(f"temporal_split: gap must be >= 0, got {gap}")
    b_train = int(math.floor(n * (1 - val_fraction - test_fraction) + 1e-9))
    b_val = int(math.floor(n * (1 - test_fraction) + 1e-9))
    parts = [("train", 0, b_train)]
    end = b_train
    if val_fraction > 0:
        parts.append(("val", end + gap, b_val))
        end = b_val
    if test_fraction > 0:
        parts.append(("test", end + gap, n))
    for split, a, b in parts:
        if b <= a:
            raise ValueError(f"temporal_split: {n} frames are too few for split {split!r} "
                             f"(val={val_fraction}, test={test_fraction}, gap={gap})")
    return parts


def lafan_test2_parts(n_test2: int, *, gap: int = LAFAN_GAP, test_fraction: float = 0.3,
                      test2_val_fraction: float = LAFAN_TEST2_VAL_FRACTION) -> list[tuple[str, int, int]]:
    """test2.bvh's part of `lafan_split_plan`: [(split, start, end)]."""
    return temporal_split(n_test2, val_fraction=test2_val_fraction, test_fraction=test_fraction,
                          gap=gap)


def lafan_split_plan(n_test: int, n_test2: int, *, gap: int = LAFAN_GAP, val_fraction: float = 0.1,
                     test_fraction: float = 0.3,
                     test2_val_fraction: float = LAFAN_TEST2_VAL_FRACTION) -> list[dict]:
    """The LAFAN1 split as pure data: [{clip, split, start, end}] (frames at the store fps).

    test.bvh: train | gap | val (last ``val_fraction``); test2.bvh: train (first 70%) | gap | test;
    plus the whole of test2.bvh as "cross_clip". See the module docstring.
    ``test2_val_fraction`` > 0 (the default, `LAFAN_TEST2_VAL_FRACTION`) also takes a validation
    part from test2.bvh, just before its test part (train | gap | val | gap | test, the test
    frames unchanged): a validation split holding both clips' motion, paid for with that many of
    test2.bvh's training frames (+ a gap); 0 gives the older plan, validation from test.bvh only.
    """
    plan = [dict(clip="test.bvh", split=s, start=a, end=b)
            for s, a, b in temporal_split(n_test, val_fraction=val_fraction, gap=gap)]
    plan += [dict(clip="test2.bvh", split=s, start=a, end=b)
             for s, a, b in lafan_test2_parts(n_test2, gap=gap, test_fraction=test_fraction,
                                              test2_val_fraction=test2_val_fraction)]
    plan.append(dict(clip="test2.bvh", split="cross_clip", start=0, end=n_test2))
    return plan



def carve(n: int, split: str, val_fraction: float, test_fraction: float, gap: int):
    """One part [(split, 0, n)] when no fraction is set, else `temporal_split`."""
    if val_fraction == 0 and test_fraction == 0:
        return [(split, 0, n)]
    return temporal_split(n, val_fraction=val_fraction, test_fraction=test_fraction, gap=gap)
