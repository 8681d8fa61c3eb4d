"""DSO-style gradient keypoint selection (DESIGN.md point 4), vectorised over a batch.

The selector follows the logic of DSO's ``PixelSelector`` (Engel et al., "Direct Sparse Odometry", 2017):

1. Grayscale on 0-255, central-difference gradients and squared gradient magnitude on a 3-level pyramid
   (each level the 2x2 average of the one below, gradients recomputed on every level).
2. Block-wise adaptive thresholds: per 32x32 block a histogram of ``floor(|grad|)`` (capped at 48), its
   median (quantile 0.5) plus 7, averaged over the 3x3 neighbouring blocks and squared.
3. Hierarchical cells: the image is split into ``pot x pot`` cells (level 0), ``2pot`` cells (level 1) and
   ``4pot`` cells (level 2). A level-0 cell takes its best pixel above the block threshold. A ``2pot`` cell
   without any level-0 point takes its best pixel whose level-1 gradient beats ``0.75 x`` the threshold,
   and a ``4pot`` cell with neither takes its best pixel whose level-2 gradient beats ``0.75^3 x`` (DSO's
   ``pixelTH2 = pixelTH1 * dw^2``). So weakly textured areas still get sparse points.
4. "Best" is the largest ``|grad . d|`` for a random direction ``d`` per cell (one of 16 directions over
   180 degrees), so the points of a cell do not all sit on edges of one orientation.
5. Adaptive cell size: the number of points behaves like ``K / (pot + 1)^2``; ``pot`` is re-estimated from
   the achieved count (DSO's ``makeMaps`` recursion) for a few iterations, and the points are randomly
   subsampled to the wanted count when there are more.

Differences from DSO, on purpose: thresholds also cover partial 32x32 blocks at the right and bottom edge
(DSO drops them and reads past its threshold row); the border exclusion is symmetric (``border`` pixels on
every side); an optional field-of-view mask removes pixels outside it (and within ``border`` px of its edge)
from the candidates, and removes gradients whose stencil touches the outside from the histograms and the
pyramid tests, so a black border's edge neither attracts points nor raises thresholds; the random
directions come from a seeded ``torch.Generator`` instead of ``rand()`` indexed by the point count; a cell
size is re-tried while the count is below 90% of the wanted one (DSO: 80%, and at most one retry), and of
the sizes tried the one with the fewest points above 90% is kept (least random thinning, so the cells'
spread survives); exact ties of ``|grad . d|`` inside a cell go to the first pixel in raster order (DSO:
its nested loop order), which only matters for identical gradients.

Everything is computed with torch on the input's device; each image of a batch is processed independently
(same seed for every image), so an image gives the same keypoints alone or inside any batch.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from functools import lru_cache

import torch
import torch.nn.functional as F

__all__ = [
    "select_keypoints",
    "pixel_selection_map",
    "block_gradient_thresholds",
    "grayscale_255",
    "KeypointSelector",
    "DEFAULT_NUM_POINTS",
]

logger = logging.getLogger(__name__)

DEFAULT_NUM_POINTS = 2000
BLOCK_SIZE = 32  # DSO's histogram block
HIST_CAP = 48  # gradient magnitudes above this share the last histogram bin
HIST_QUANTILE = 0.5  # setting_minGradHistCut
HIST_OFFSET = 7.0  # setting_minGradHistAdd
DOWNWEIGHT_PER_LEVEL = 0.75  # setting_gradDownweightPerLevel
NUM_DIRECTIONS = 16
MAX_OVERSAMPLING = 4.0  # DSO re-selects with a larger pot only beyond 4x too many points
_GRAY_WEIGHTS = (0.299, 0.587, 0.114)  # ITU-R BT.601, as OpenCV and Kornia


@dataclass
class _Prepared:
    """Per-pixel quantities that do not depend on the cell size."""

    level_grads: torch.Tensor  # B,3,2,H,W: level-0 gradient (x, y) where the level-l test passes, else 0
    candidate: torch.Tensor  # B,H,W: inside the image border margin and the eroded mask

    def index(self, idx: torch.Tensor) -> _Prepared:
        return _Prepared(self.level_grads[idx], self.candidate[idx])


def _check_images(images: torch.Tensor, mask: torch.Tensor | None) -> None:
    if images.ndim != 4 or images.shape[1] not in (1, 3):
        raise ValueError(f"images must be B,3,H,W (RGB) or B,1,H,W (gray), got {tuple(images.shape)}")
    if not images.is_floating_point():
        raise ValueError(f"images must be float in [0, 1], got dtype {images.dtype}")
    if mask is not None:
        b, _, h, w = images.shape
        if mask.ndim != 4 or tuple(mask.shape) != (b, 1, h, w):
            raise ValueError(f"mask must be B,1,H,W = {(b, 1, h, w)}, got {tuple(mask.shape)}")


def grayscale_255(images: torch.Tensor) -> torch.Tensor:
    """Grayscale on 0-255 ``B,H,W`` (float32) from ``B,3,H,W`` RGB or ``B,1,H,W`` gray images in [0, 1]."""
    images = images.float()
    if images.shape[1] == 3:
        r, g, b = (255.0 * c for c in _GRAY_WEIGHTS)
        return images[:, 0] * r + images[:, 1] * g + images[:, 2] * b
    return images[:, 0] * 255.0


def _and_over_window(valid: torch.Tensor, radius: int, dim: int) -> torch.Tensor:
    """AND over a centred window of ``2 radius + 1`` along ``dim`` (outside counts as True), by doubling
    shifted ANDs: a few boolean ops instead of a max-pool, which is slow on CPU for small windows."""
    k = 2 * radius + 1
    n = valid.shape[dim]
    pad_shape = list(valid.shape)
    pad_shape[dim] = radius
    pad = torch.ones(pad_shape, dtype=torch.bool, device=valid.device)
    acc = torch.cat([pad, valid, pad], dim)  # length n + 2r; acc[i] = AND of padded[i : i + span]
    span = 1
    while 2 * span <= k:
        length = acc.shape[dim] - span
        acc = acc.narrow(dim, 0, length) & acc.narrow(dim, span, length)
        span *= 2
    if span < k:
        acc = acc.narrow(dim, 0, n) & acc.narrow(dim, k - span, n)
    return acc


def _erode(valid: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary erosion of ``B,H,W`` bool by a square of half-size ``radius``; outside the image counts as
    valid (callers exclude the image border separately)."""
    if radius <= 0:
        return valid
    return _and_over_window(_and_over_window(valid, radius, 1), radius, 2)


def _all_of_2x2(valid: torch.Tensor | None) -> torch.Tensor | None:
    """Mask of the next pyramid level: a coarse pixel is valid only if its four children are."""
    if valid is None:
        return None
    return F.avg_pool2d(valid.float().unsqueeze(1), 2).squeeze(1) > 0.999


def _interior(h: int, w: int, margin: int, device: torch.device) -> torch.Tensor:
    """``H,W`` bool: True at least ``margin`` pixels away from every image edge."""
    ys = torch.arange(h, device=device)
    xs = torch.arange(w, device=device)
    in_y = (ys >= margin) & (ys <= h - 1 - margin)
    in_x = (xs >= margin) & (xs <= w - 1 - margin)
    return in_y[:, None] & in_x[None, :]


def _central_gradients(
    image: torch.Tensor, valid: torch.Tensor | None
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Central differences ``0.5 (I[x+1] - I[x-1])`` as DSO. ``image``: ``B,h,w``; ``valid``: ``B,h,w`` bool
    or None (all valid).

    Returns (gx, gy, |g|^2, grad_valid); a gradient is valid where its 3x3 neighbourhood is valid and it is
    not on the image edge. Invalid gradients are zero.
    """
    b, h, w = image.shape
    gx = torch.zeros_like(image)
    gy = torch.zeros_like(image)
    gx[:, 1:-1, 1:-1] = 0.5 * (image[:, 1:-1, 2:] - image[:, 1:-1, :-2])
    gy[:, 1:-1, 1:-1] = 0.5 * (image[:, 2:, 1:-1] - image[:, :-2, 1:-1])
    grad_valid = _interior(h, w, 1, image.device).expand(b, h, w)
    if valid is not None:
        grad_valid = grad_valid & _erode(valid, 1)
        zero = torch.zeros((), device=image.device, dtype=image.dtype)
        gx = torch.where(grad_valid, gx, zero)
        gy = torch.where(grad_valid, gy, zero)
    return gx, gy, gx * gx + gy * gy, grad_valid


def _upsample_nearest(x: torch.Tensor, factor: int, h: int, w: int, fill: float | bool) -> torch.Tensor:
    """Level-l map ``B,h_l,w_l`` to level 0 ``B,h,w``: pixel (y, x) reads (y // factor, x // factor) as DSO's
    ``(int)(x * 0.5 + 0.25)``; rows/columns past the pyramid (odd sizes) get ``fill``."""
    b, hl, wl = x.shape
    up = x[:, :, None, :, None].expand(b, hl, factor, wl, factor).reshape(b, hl * factor, wl * factor)
    up = up[:, :h, :w]
    pad_h, pad_w = h - up.shape[1], w - up.shape[2]
    if pad_h or pad_w:
        up = F.pad(up.float(), (0, pad_w, 0, pad_h), value=float(fill)).to(x.dtype)
    return up


def block_gradient_thresholds(
    sq_grad: torch.Tensor,
    hist_valid: torch.Tensor,
    block: int = BLOCK_SIZE,
    quantile: float = HIST_QUANTILE,
    offset: float = HIST_OFFSET,
) -> torch.Tensor:
    """DSO's ``makeHists``: per-block thresholds on the squared gradient, ``B,nby,nbx`` (float32).

    ``sq_grad``: ``B,H,W`` squared gradient magnitude (0-255 intensity units); ``hist_valid``: ``B,H,W`` bool,
    pixels that enter the histograms. Per block the quantile of ``min(floor(|g|), 48)`` (DSO's
    ``computeHistQuantil``: the first bin whose cumulative count exceeds ``floor(n * quantile + 0.5)``) plus
    ``offset``; then the mean over the 3x3 neighbouring non-empty blocks, squared. Blocks whose whole
    neighbourhood is empty get +inf. Partial blocks at the right/bottom edge are blocks too.
    """
    b, h, w = sq_grad.shape
    nby, nbx = math.ceil(h / block), math.ceil(w / block)
    nbins = HIST_CAP + 1
    g = torch.sqrt(sq_grad).floor().clamp_(max=HIST_CAP).long()
    block_y = (torch.arange(h, device=g.device) // block).view(1, h, 1)
    block_x = (torch.arange(w, device=g.device) // block).view(1, 1, w)
    batch = torch.arange(b, device=g.device).view(b, 1, 1)
    key = ((batch * nby + block_y) * nbx + block_x) * nbins + g
    num_keys = b * nby * nbx * nbins
    key = torch.where(hist_valid, key, num_keys)  # excluded pixels go to one extra bin, dropped below
    hist = torch.bincount(key.flatten(), minlength=num_keys + 1)[:num_keys].view(b, nby, nbx, nbins)
    count = hist.sum(-1)
    target = torch.floor(count.float() * quantile + 0.5).long()
    # first bin i with cumsum(hist)[i] > target == number of bins with cumsum <= target
    q = (hist.cumsum(-1) <= target.unsqueeze(-1)).sum(-1).float()
    ths = q + offset
    nonempty = (count > 0).float()
    ones = torch.ones(1, 1, 3, 3, device=g.device)
    total = F.conv2d((ths * nonempty).unsqueeze(1), ones, padding=1).squeeze(1)
    num = F.conv2d(nonempty.unsqueeze(1), ones, padding=1).squeeze(1)
    mean = total / num.clamp(min=1.0)
    return torch.where(num > 0, mean * mean, torch.full_like(mean, float("inf")))


def _prepare(
    images: torch.Tensor, mask: torch.Tensor | None, border: int, threshold_factor: float
) -> _Prepared:
    """Gradients, pyramid tests and thresholds of a batch (independent of the cell size)."""
    b, _, h, w = images.shape
    device = images.device
    gray0 = grayscale_255(images)
    in_mask = None if mask is None else mask[:, 0] > 0.5
    gx0, gy0, sq0, gvalid0 = _central_gradients(gray0, in_mask)

    # Pyramid: 2x2 means (floor sizes, as DSO's wG[l] = w >> l), gradients recomputed per level.
    gray1 = F.avg_pool2d(gray0.unsqueeze(1), 2).squeeze(1)
    gray2 = F.avg_pool2d(gray1.unsqueeze(1), 2).squeeze(1)
    mask1 = _all_of_2x2(in_mask)
    mask2 = _all_of_2x2(mask1)
    _, _, sq1, gvalid1 = _central_gradients(gray1, mask1)
    _, _, sq2, gvalid2 = _central_gradients(gray2, mask2)
    sq1 = _upsample_nearest(sq1, 2, h, w, 0.0)
    sq2 = _upsample_nearest(sq2, 4, h, w, 0.0)
    gvalid1 = _upsample_nearest(gvalid1, 2, h, w, False)
    gvalid2 = _upsample_nearest(gvalid2, 4, h, w, False)

    ths = block_gradient_thresholds(sq0, gvalid0)
    th0 = _upsample_nearest(ths, BLOCK_SIZE, h, w, float("inf")) * threshold_factor

    # Candidates keep `border` px from the image edge and from the mask's edge (patches need neighbours).
    candidate = _interior(h, w, border, device).expand(b, h, w) & gvalid0
    if in_mask is not None:
        candidate = candidate & _erode(in_mask, border)
    # A pixel competes at level l if it is a candidate and the level-l gradient (read at its coarse pixel)
    # beats the level's threshold; the competition itself uses the level-0 gradient, as in DSO.
    pass0 = candidate & (sq0 > th0)
    pass1 = candidate & gvalid1 & (sq1 > th0 * DOWNWEIGHT_PER_LEVEL)
    pass2 = candidate & gvalid2 & (sq2 > th0 * DOWNWEIGHT_PER_LEVEL**3)
    passed = torch.stack([pass0, pass1, pass2], 1).unsqueeze(2)  # B,3,1,H,W
    level_grads = torch.stack([gx0, gy0], 1).unsqueeze(1) * passed
    return _Prepared(level_grads, candidate)


@lru_cache(maxsize=16)
def _direction_pattern(h: int, w: int, seed: int, device: torch.device) -> torch.Tensor:
    """``3,H,W`` int64 direction indices (0-15), one map per pyramid level; a cell with origin (y, x) at
    level l uses entry [l, y, x], so the directions are fixed by the seed whatever the cell size."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, NUM_DIRECTIONS, (3, h, w), generator=gen).to(device)


@lru_cache(maxsize=8)
def _directions(device: torch.device) -> torch.Tensor:
    """``16,2`` unit vectors at k * 180/16 degrees (DSO's direction set; |g . d| makes d and -d equal)."""
    angles = torch.arange(NUM_DIRECTIONS, dtype=torch.float64) * (math.pi / NUM_DIRECTIONS)
    return torch.stack([torch.cos(angles), torch.sin(angles)], -1).float().to(device)


def _select_at_potential(prep: _Prepared, pot: int, seed: int) -> torch.Tensor:
    """DSO's ``select`` for one cell size: ``B,H,W`` uint8 map, 0 = none, 1/2/4 = point of level 0/1/2."""
    b, _, _, h, w = prep.level_grads.shape
    device = prep.level_grads.device
    s2 = 4 * pot
    hp, wp = math.ceil(h / s2) * s2, math.ceil(w / s2) * s2
    grads = prep.level_grads
    if hp != h or wp != w:
        grads = F.pad(grads, (0, wp - w, 0, hp - h))  # B,3,2,hp,wp; padding never passes a test
    pattern = _direction_pattern(h, w, seed, device)
    dirs = _directions(device)

    best_index, best_found = [], []
    for level in range(3):
        s = pot * 2**level
        ny, nx = hp // s, wp // s
        d = dirs[pattern[level, ::s, ::s]]  # one random direction per cell; nY,nX,2 (edge cells clipped)
        d = F.pad(d.permute(2, 0, 1), (0, nx - d.shape[1], 0, ny - d.shape[0]))
        # |g . d| with d broadcast over each cell (no copy); zero where the level's test failed
        score = (
            grads[:, level, 0].view(b, ny, s, nx, s) * d[0].view(1, ny, 1, nx, 1)
            + grads[:, level, 1].view(b, ny, s, nx, s) * d[1].view(1, ny, 1, nx, 1)
        ).abs()
        value, index = F.max_pool2d(score.view(b, 1, hp, wp), s, s, return_indices=True)
        best_found.append(value[:, 0] > 0)  # DSO starts bestVal at 0: a zero projection never counts
        best_index.append(index[:, 0])

    def any_in(found: torch.Tensor, k: int) -> torch.Tensor:
        """Any True in each k x k group of cells."""
        n, ny, nx = found.shape
        return found.view(n, ny // k, k, nx // k, k).any(4).any(2)

    chosen0 = best_found[0]
    # A 2pot cell with a level-0 point gets no level-1 point; a 4pot cell with a level-0 point or any
    # level-1 candidate gets no level-2 point (DSO's bestIdx3/bestIdx4 = -2 flags).
    chosen1 = best_found[1] & ~any_in(chosen0, 2)
    chosen2 = best_found[2] & ~(any_in(chosen0, 4) | any_in(best_found[1], 2))

    level_map = torch.zeros(b, hp * wp, dtype=torch.uint8, device=device)
    for code, chosen, index in zip((1, 2, 4), (chosen0, chosen1, chosen2), best_index):
        bi, ci, cj = torch.nonzero(chosen, as_tuple=True)
        level_map[bi, index[bi, ci, cj]] = code
    return level_map.view(b, hp, wp)[:, :h, :w]


def _check_params(num_points: int | None, border: int, potential: int | None) -> None:
    if num_points is not None and num_points < 1:
        raise ValueError(f"num_points must be >= 1, got {num_points}")
    if border < 1:
        raise ValueError(f"border must be >= 1 pixel, got {border}")
    if potential is not None and potential < 1:
        raise ValueError(f"potential must be >= 1, got {potential}")


def pixel_selection_map(
    images: torch.Tensor,
    potential: int,
    mask: torch.Tensor | None = None,
    seed: int = 0,
    border: int = 4,
    threshold_factor: float = 1.0,
) -> torch.Tensor:
    """DSO's selection for a fixed cell size ``potential``: ``B,H,W`` uint8 map (0 none, 1/2/4 level 0/1/2).

    ``images``: ``B,3,H,W`` or ``B,1,H,W`` in [0, 1]; ``mask``: optional ``B,1,H,W`` field of view.
    """
    _check_images(images, mask)
    _check_params(None, border, potential)
    return _select_at_potential(_prepare(images, mask, border, threshold_factor), potential, seed)


def _next_potential(pot: int, have: int, want: int, tolerance: float) -> int | None:
    """DSO's makeMaps rule, count ~ K / (pot+1)^2: too few points -> smaller pot, more than 4x too many ->
    larger pot, else keep (None). "Too few" is below ``(1 - tolerance) * want`` (DSO: 0.8)."""
    too_few = have < (1.0 - tolerance) * want
    if not too_few and have <= MAX_OVERSAMPLING * want:
        return None
    if too_few and pot <= 1:
        return None
    ideal = max(1, int(math.sqrt(have * (pot + 1) ** 2 / want) - 1)) if have > 0 else 1
    return min(ideal, pot - 1) if too_few else max(ideal, pot + 1)


def select_keypoints(
    images: torch.Tensor,
    num_points: int = DEFAULT_NUM_POINTS,
    seed: int = 0,
    mask: torch.Tensor | None = None,
    border: int = 4,
    threshold_factor: float = 1.0,
    initial_potential: int | None = None,
    max_iterations: int = 4,
    count_tolerance: float = 0.1,
) -> tuple[torch.Tensor, torch.Tensor]:
    """DSO-style gradient keypoints, padded to ``num_points`` per image.

    Args:
        images: ``B,3,H,W`` RGB or ``B,1,H,W`` gray, float in [0, 1].
        num_points: wanted points per image N (2000 suits 320x256, about one per 40 pixels).
        seed: fixes the cell directions and the subsampling (the same for every image of the batch).
        mask: optional ``B,1,H,W`` field of view (True or > 0.5 = inside); no point lies outside it or
            within ``border`` px of its edge.
        border: no point lies within this many pixels of the image edge (>= 1; the patch pattern's stride-2
            neighbours need 2).
        threshold_factor: multiplies the block thresholds (DSO's ``thFactor``).
        initial_potential: first cell size; default ``floor(sqrt(candidate pixels / N))``, the size that would
            give N points on a fully textured image.
        max_iterations: selections per image while adapting the cell size.
        count_tolerance: a selection with at least ``(1 - count_tolerance) * N`` points is accepted (then
            fewer than N rows may be valid); below that a smaller cell size is tried (DSO uses 0.2).

    Returns:
        keypoints_xy: ``B,N,2`` float32 pixel coordinates (x, y) at integer pixel centres, in raster order;
        valid: ``B,N`` bool. Rows past an image's count are padding: valid False and xy (0, 0). When more
        points are found than wanted, a random subset (without replacement, from ``seed``) is kept.
    """
    _check_images(images, mask)
    _check_params(num_points, border, initial_potential)
    if not 0.0 <= count_tolerance < 1.0:
        raise ValueError(f"count_tolerance must be in [0, 1), got {count_tolerance}")
    b, _, h, w = images.shape
    device = images.device
    prep = _prepare(images, mask, border, threshold_factor)
    num_candidates = prep.candidate.flatten(1).sum(1).tolist()

    pots = [initial_potential or max(1, int(math.sqrt(max(n, 1) / num_points))) for n in num_candidates]
    tried: list[dict[int, tuple[int, torch.Tensor]]] = [{} for _ in range(b)]  # pot -> (count, map)
    active = list(range(b))
    for _ in range(max_iterations):
        if not active:
            break
        still_active = []
        for pot in sorted({pots[i] for i in active}):
            group = [i for i in active if pots[i] == pot]
            group_prep = prep if len(group) == b else prep.index(torch.tensor(group, device=device))
            maps = _select_at_potential(group_prep, pot, seed)
            counts = (maps > 0).flatten(1).sum(1).tolist()
            for j, i in enumerate(group):
                tried[i][pot] = (counts[j], maps[j])
                nxt = _next_potential(pot, counts[j], num_points, count_tolerance)
                if nxt is not None and nxt not in tried[i]:
                    pots[i] = nxt
                    still_active.append(i)
        active = still_active

    keypoints = torch.zeros(b, num_points, 2, dtype=torch.float32, device=device)
    valid = torch.zeros(b, num_points, dtype=torch.bool, device=device)
    for i in range(b):
        enough = [p for p, (n, _) in tried[i].items() if n >= (1.0 - count_tolerance) * num_points]
        # Prefer the fewest points that (nearly) reach N: least subsampling, so the spread of the cells
        # survives (random subsampling of a too-fine selection keeps its clusters on strong edges).
        if enough:
            pot = min(enough, key=lambda p: tried[i][p][0])
        else:
            pot = max(tried[i], key=lambda p: tried[i][p][0])
        count, level_map = tried[i][pot]
        yx = torch.nonzero(level_map)  # raster order
        if count > num_points:
            gen = torch.Generator().manual_seed(seed)
            keep = torch.randperm(count, generator=gen)[:num_points].sort().values.to(device)
            yx = yx[keep]
        n = yx.shape[0]
        keypoints[i, :n] = yx.flip(-1).float()
        valid[i, :n] = True
        logger.debug(
            "image %d: pot %d, %d points found, %d kept (tried %s)",
            i,
            pot,
            count,
            n,
            {p: c for p, (c, _) in tried[i].items()},
        )
    return keypoints, valid


class KeypointSelector(torch.nn.Module):
    """Module wrapper of :func:`select_keypoints` holding its settings; no learned state, no gradients.

    ``forward(images B,3|1,H,W, mask B,1,H,W | None) -> (keypoints_xy B,N,2, valid B,N)``.
    """

    def __init__(
        self,
        num_points: int = DEFAULT_NUM_POINTS,
        seed: int = 0,
        border: int = 4,
        threshold_factor: float = 1.0,
        max_iterations: int = 4,
        count_tolerance: float = 0.1,
    ):
        super().__init__()
        _check_params(num_points, border, None)
        self.num_points = num_points
        self.seed = seed
        self.border = border
        self.threshold_factor = threshold_factor
        self.max_iterations = max_iterations
        self.count_tolerance = count_tolerance

    @torch.no_grad()
    def forward(
        self, images: torch.Tensor, mask: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        return select_keypoints(
            images.detach(),
            num_points=self.num_points,
            seed=self.seed,
            mask=mask,
            border=self.border,
            threshold_factor=self.threshold_factor,
            max_iterations=self.max_iterations,
            count_tolerance=self.count_tolerance,
        )

    def extra_repr(self) -> str:
        return f"num_points={self.num_points}, seed={self.seed}, border={self.border}"
