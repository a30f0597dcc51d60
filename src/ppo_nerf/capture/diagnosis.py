"""Why too few images registered, and what to try: one clause for process-data's one-line error.

Plain data in, a sentence out (no pycolmap): what SIFT found per image and which pairs passed
geometric verification (:class:`ppo_nerf.capture.colmap.SfMResult`) tell the likely cause apart:

- features too few on the images that failed: they are small or blurred (at a few hundred pixels
  SIFT finds a few hundred features, too few for photos far apart);
- the images that failed match no other: they overlap too little with the rest;
- no model at all although pairs match: no pair good enough to start from (too little overlap,
  or too little baseline between the views that do overlap);
- frames of a video matched exhaustively, or photos matched in name order: the other matcher.
"""

from __future__ import annotations

import statistics

FEW_FEATURES = 1000
"""Median SIFT features per failed image below which the images count as too small or blurred
(buddha at 480 px: 600 to 850 per photo, and none registered; at full size, thousands)."""


def diagnose(failed: list[str], keypoints: dict[str, int], verified_pairs: dict[str, int], any_model: bool,
             video: bool, matcher: str, feature_size: int, largest_side: int) -> str:
    """The cause and the fix, as "why: what to try", for the images in ``failed`` (names as in the
    two dicts). ``largest_side``: the longest side COLMAP saw; ``video``: the images are a video's frames."""
    counts = [keypoints.get(n, 0) for n in failed] or [0]
    median = int(statistics.median(counts))
    unmatched = [n for n in failed if verified_pairs.get(n, 0) == 0]
    if median < FEW_FEATURES:
        why = f"features too few: SIFT found a median of {median} per unregistered image"
        fix = "the photos are small or blurred: give sharper photos, at full size"
        if largest_side < feature_size:
            fix += f" (the largest here is {largest_side} px; SIFT looks at up to --feature-size {feature_size})"
        elif feature_size > 0:
            fix += f" or a larger --feature-size (now {feature_size} px)"
    elif len(unmatched) > len(failed) // 2:
        why = f"{len(unmatched)} of the {len(failed)} unregistered images match no other image"
        fix = "the photos overlap too little: take more, closer together (each part seen in three or more)"
    elif not any_model:
        why = "no initial pair: no two images share enough verified matches seen from far enough apart"
        fix = "the photos overlap too little: take more, closer together"
    else:
        why = "the unregistered images match others, but too weakly to be placed"
        fix = "take more photos between them, closer together"
    if video and matcher == "exhaustive":
        fix += "; for a video's frames try --matcher sequential"
    elif not video and matcher == "sequential":
        fix += "; photos not taken in name order need --matcher exhaustive"
    return f"{why}; {fix}"
