"""CoHOG (Zaffar et al., RA-L 2020) as the authors' code runs it (``../shared/specs/vpr_metrics.md`` section 4).

Per image (gray uint8, resized to S x S, S = 512 by default):

1. ``I = sqrt(img / max(img)) * 255`` (float64); an all-black image gives ``I = 0`` instead of NaN.
2. ``Gx, Gy = Sobel(I, CV_64F, ksize=5)``; magnitude ``|0.5 Gx + 0.5 Gy|`` (the reference's ``addWeighted``,
   not ``sqrt(Gx^2 + Gy^2)``); angle ``cv2.phase(Gx, Gy, degrees)`` in [0, 360].
3. Per 16x16 cell, 8 signed bins of 45 degrees with linear interpolation, in float32 as the reference's Cython
   does: ``k = int(theta / 45)``, ``f = fmod(theta, 45) / 45``; ``mag * (1 - f)`` to bin k and ``mag * f`` to
   bin (k + 1) mod 8, except k == 8 (theta == 360), which goes to bins 7 and 0 (so all of it to bin 7).
4. Region (i, j) = cells [i,j], [i,j+1], [i+1,j], [i+1,j+1] (32-D), divided by its L2 norm (rounded to
   float32, as the reference) when non-zero; R = (S/16 - 1)^2 regions, row-major: 961 at 512, 225 at 256.
5. Entropy mask (used on the query side only): E = ``skimage.filters.rank.entropy`` (disk(5), bits) of the
   image resized to 100x100 (cv2 bilinear), resized back to S x S (cv2 bilinear); region entropy
   ``e = sum(E over the region's 32x32 px) / (8 * 32 * 32)``; ``g = 1 if e >= ET else 0``.

The descriptor is one float32 vector per image, ``[regions (R * 32, row-major) | g (R)]``, D = 33 R, so the
descriptor cache can store it. ``similarity`` implements the matching:
``score(q, r) = sum_i g_i max_j <Q_i, P_j> / sum_i g_i`` with the query's regions Q and the reference's P
(all reference regions take part). Where no query region passes the threshold (sum g = 0; the reference code
divides by zero and scores NaN) hbvpr falls back to all R query regions.

Variants: ``"authors"`` (method ``CoHOG``, ET 0.5, CoHOG_Results_RAL2019) and ``"vprbench"``
(``CoHOG-vprbench``, ET 0.4, VPR-Bench). Both use 512x512; ``size_px=256`` gives the paper's "parameters for
256x256" (225 regions). The authors read images with ``cv2.imread(path, 0)``; images reach a describer as
RGB arrays, so both variants convert with ``COLOR_RGB2GRAY`` (VPR-Bench's conversion), which can differ from
a decoder's own grayscale by one grey level. Matching runs in float32 BLAS as the authors' ``main.py``
(VPR-Bench casts to float64; the difference is below 1e-6 in the score).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from ...contracts import prepared_batch, rgb_uint8
from ...errors import HbvprError
from ...util import usable_cpus
from .base import BaseDescriber

VARIANTS = ("authors", "vprbench")
_ENTROPY_SIZE_PX = 100
_ENTROPY_DISK_RADIUS = 5
_MATCH_ROWS = 128  # query regions per product block
_MATCH_BLOCK_FLOATS = 128 * 1024  # one product block: at most 512 KiB of float32 (stays in L2)
_MATCH_GROUP_FLOATS = 2 * 1024 * 1024  # references transposed at a time: at most 8 MiB of float32


@dataclass(frozen=True)
class CohogConfig:
    """CoHOG parameters: image side S (pixels), cell side, bins, entropy threshold ET."""

    size_px: int = 512
    cell_px: int = 16
    nbins: int = 8
    entropy_threshold: float = 0.5

    @property
    def cells_per_side(self) -> int:
        """Return S / cell."""
        return self.size_px // self.cell_px

    @property
    def n_regions(self) -> int:
        """Return R = (S / cell - 1)^2."""
        return (self.cells_per_side - 1) ** 2

    @property
    def region_dim(self) -> int:
        """Return the length of one region descriptor: 4 cells * nbins."""
        return 4 * self.nbins


def _check_config(config: CohogConfig) -> None:
    """Raise HbvprError for parameters the algorithm cannot run with."""
    if config.cell_px <= 0 or config.size_px <= 0 or config.nbins <= 1:
        raise HbvprError(f"CoHOG: size, cell and bins must be positive (got {config})")
    if config.size_px % config.cell_px or config.cells_per_side < 2:
        raise HbvprError(
            f"CoHOG option size_px={config.size_px} must be a multiple of the cell ({config.cell_px} px) "
            "and at least two cells"
        )
    if 360 % config.nbins:
        raise HbvprError(f"CoHOG: 360 degrees must split into whole bins, got nbins={config.nbins}")
    if not 0.0 <= config.entropy_threshold <= 1.0:
        raise HbvprError(f"CoHOG entropy threshold must lie in [0, 1], got {config.entropy_threshold}")


def gradients(gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Return the reference's gradient magnitude and angle: uint8 [S, S] -> (float64 [S, S], degrees [S, S]).

    ``I = sqrt(gray / max(gray)) * 255``; ``mag = |0.5 Sobel_x(I) + 0.5 Sobel_y(I)|`` (ksize 5);
    ``angle = cv2.phase(Gx, Gy, degrees)``.
    """
    peak = float(gray.max())
    if peak > 0:
        image = np.sqrt(gray / peak) * 255.0
    else:
        image = np.zeros(gray.shape, dtype=np.float64)
    gx = cv2.Sobel(image, cv2.CV_64F, 1, 0, ksize=5)
    gy = cv2.Sobel(image, cv2.CV_64F, 0, 1, ksize=5)
    magnitude = np.abs(cv2.addWeighted(gx, 0.5, gy, 0.5, 0))
    angle = cv2.phase(gx, gy, angleInDegrees=True)
    return magnitude, angle


@njit(cache=True)
def _bin_cells(mag32, ang32, cell, n_cells, nbins, unit):  # pragma: no cover - compiled
    """Accumulate float32 per-pixel contributions into float64 [n_cells, n_cells, nbins], pixel order."""
    hist = np.zeros((n_cells, n_cells, nbins), dtype=np.float64)
    one = np.float32(1.0)
    for y in range(mag32.shape[0]):
        ci = y // cell
        for x in range(mag32.shape[1]):
            cj = x // cell
            theta = ang32[y, x]
            k = int(theta / unit)
            frac = np.float32(np.fmod(theta, unit) / unit)
            strength = mag32[y, x]
            if k >= nbins:
                k_low, k_high = nbins - 1, 0
            else:
                k_low, k_high = k, (k + 1) % nbins
            hist[ci, cj, k_low] += np.float32(strength * np.float32(one - frac))
            hist[ci, cj, k_high] += np.float32(strength * frac)
    return hist


def cell_histograms(magnitude: np.ndarray, angle: np.ndarray, config: CohogConfig) -> np.ndarray:
    """Bin gradients into signed cell histograms: [S, S] x2 -> float64 [S/cell, S/cell, nbins].

    Per pixel (float32, as the reference's Cython): ``k = int(theta / u)``, ``f = fmod(theta, u) / u`` with
    u = 360/nbins; ``mag (1 - f)`` to bin k, ``mag f`` to bin (k+1) % nbins; k == nbins (theta == 360) ->
    bins nbins-1 and 0. Sums run in float64 in pixel order (the reference's order).
    """
    mag32 = np.ascontiguousarray(magnitude, dtype=np.float32)
    ang32 = np.ascontiguousarray(angle, dtype=np.float32)
    return _bin_cells(mag32, ang32, config.cell_px, config.cells_per_side, config.nbins,
                      np.float32(360 // config.nbins))


def region_descriptors(cells: np.ndarray) -> np.ndarray:
    """Concatenate 2x2 cells into L2-normalised regions: float64 [C, C, B] -> float32 [(C-1)^2, 4B].

    Region (i, j) = cells[i,j] | cells[i,j+1] | cells[i+1,j] | cells[i+1,j+1], divided by its norm
    (the norm rounded to float32, as the reference) when the norm is non-zero; row-major over (i, j).
    """
    blocks = np.concatenate(
        [cells[:-1, :-1], cells[:-1, 1:], cells[1:, :-1], cells[1:, 1:]], axis=-1
    ).reshape(-1, 4 * cells.shape[2])
    sum_sq = np.zeros(blocks.shape[0], dtype=np.float64)
    for column in range(blocks.shape[1]):  # sequential order, as the reference's Python sum
        sum_sq += blocks[:, column] ** 2
    norm = np.sqrt(sum_sq).astype(np.float32).astype(np.float64)
    safe = np.where(norm != 0, norm, 1.0)
    return (blocks / safe[:, None]).astype(np.float32)


def _entropy_filter():
    """Return (skimage.filters.rank.entropy, skimage.morphology.disk), or raise HbvprError if missing."""
    try:
        from skimage.filters.rank import entropy
        from skimage.morphology import disk
    except ImportError as exc:
        raise HbvprError(
            "CoHOG needs scikit-image for its entropy map: pip install 'hbvpr[cohog]' (scikit-image>=0.21)"
        ) from exc
    return entropy, disk


def _skimage_version() -> str:
    """Return scikit-image's version (part of the cache key: the entropy map comes from it), or "missing"."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("scikit-image")
    except PackageNotFoundError:
        return "missing"


def region_entropy(gray: np.ndarray, config: CohogConfig) -> np.ndarray:
    """Return each region's mean entropy / 8 bits: uint8 [S, S] -> float64 [R] in [0, 1] (row-major).

    ``E = resize(entropy(resize(gray, 100x100), disk(5)), S x S)`` (cv2 bilinear both ways);
    ``e_ab = sum(E[c a : c a + 2c, c b : c b + 2c]) / (8 * 2c * 2c)``.
    """
    entropy, disk = _entropy_filter()
    small = cv2.resize(gray, (_ENTROPY_SIZE_PX, _ENTROPY_SIZE_PX))
    ent = entropy(small, disk(_ENTROPY_DISK_RADIUS))
    ent_full = cv2.resize(ent, (config.size_px, config.size_px))
    c = config.cell_px
    n = config.cells_per_side
    cell_sums = ent_full.reshape(n, c, n, c).sum(axis=(1, 3))
    region_sums = cell_sums[:-1, :-1] + cell_sums[:-1, 1:] + cell_sums[1:, :-1] + cell_sums[1:, 1:]
    return (region_sums / (8.0 * (2 * c) * (2 * c))).reshape(-1)


def describe_image(gray: np.ndarray, config: CohogConfig) -> tuple[np.ndarray, np.ndarray]:
    """Compute one image's CoHOG descriptor: uint8 [S, S] -> (regions float32 [R, 32], mask g float32 [R])."""
    magnitude, angle = gradients(gray)
    regions = region_descriptors(cell_histograms(magnitude, angle, config))
    mask = (region_entropy(gray, config) >= config.entropy_threshold).astype(np.float32)
    return regions, mask


class CohogDescriber(BaseDescriber):
    """Describer: gray S x S image -> [regions | entropy mask] (float32 [N, 33 R]) with its own matcher."""

    kind = "trainless"
    hooks = frozenset({"similarity"})

    def __init__(self, name: str, config: CohogConfig):
        _check_config(config)
        self.name = name
        self.config = config
        self.descriptor_dim = config.n_regions * (config.region_dim + 1)

    def cache_key(self) -> dict:
        """Return every parameter that changes the descriptor (JSON-able)."""
        c = self.config
        return {
            "method": "CoHOG", "name": self.name, "size_px": c.size_px, "cell_px": c.cell_px,
            "nbins": c.nbins, "entropy_threshold": c.entropy_threshold, "gray": "cv2.COLOR_RGB2GRAY",
            "entropy": f"rank.entropy disk({_ENTROPY_DISK_RADIUS}) at {_ENTROPY_SIZE_PX}px",
            "layout": "regions|mask", "opencv": cv2.__version__, "scikit-image": _skimage_version(),
        }

    def prepare(self, image_rgb: np.ndarray) -> np.ndarray:
        """Convert to gray and resize: uint8 RGB [H, W, 3] -> uint8 [S, S] (cv2 bilinear)."""
        image = rgb_uint8(image_rgb, self.name)
        size = (self.config.size_px, self.config.size_px)
        return cv2.resize(cv2.cvtColor(image, cv2.COLOR_RGB2GRAY), size)

    def describe(self, batch: np.ndarray) -> np.ndarray:
        """Compute descriptors: prepared uint8 [N, S, S] -> float32 [N, 33 R] = [regions (R*32) | mask (R)]."""
        s = self.config.size_px
        batch = prepared_batch(batch, self.name, (s, s), np.uint8)
        n_values = self.config.n_regions * self.config.region_dim
        out = np.empty((batch.shape[0], self.descriptor_dim), dtype=np.float32)
        for i in range(batch.shape[0]):
            regions, mask = describe_image(batch[i], self.config)
            out[i, :n_values] = regions.reshape(-1)
            out[i, n_values:] = mask
        return out

    def split(self, descriptors: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
        """Split descriptors: float [N, 33 R] -> (regions float32 [N, R, 32], mask float32 [N, R])."""
        descriptors = np.asarray(descriptors)
        if descriptors.ndim != 2 or descriptors.shape[1] != self.descriptor_dim:
            raise HbvprError(
                f"{self.name}: {what} descriptors must be [N, {self.descriptor_dim}] "
                f"({self.config.n_regions} regions at {self.config.size_px}px), got {descriptors.shape}"
            )
        r, d = self.config.n_regions, self.config.region_dim
        regions = descriptors[:, : r * d].astype(np.float32, copy=False).reshape(-1, r, d)  # a view when float32
        mask = np.asarray(descriptors[:, r * d:], dtype=np.float32)
        return regions, mask

    def similarity(self, query: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """Match by region: query [n_q, 33R], ref [n_r, 33R] -> float32 [n_q, n_r] in [0, 1].

        ``S[q, r] = sum_i g_qi max_j <Q_qi, P_rj> / sum_i g_qi``; only the query's mask is used, and a query
        with sum g = 0 uses all its regions. Computed as ``Q_kept [K, 32] @ P_block [32, b R]`` per block of
        b references for up to 128 kept query regions at a time, then a max over each reference's R regions;
        a block holds at most 128 Ki float32 values (512 KiB, cache-resident), and references are transposed
        in groups of at most 2 Mi values (8 MiB), so memory stays bounded whatever the map size. Groups run on
        ``match_threads()`` threads, each with single-threaded BLAS.
        """
        q_regions, q_mask = self.split(query, "query")
        r_regions, _ = self.split(ref, "reference")
        n_q, n_r = q_regions.shape[0], r_regions.shape[0]
        kept = [q_regions[qi][q_mask[qi] > 0] if np.any(q_mask[qi] > 0) else q_regions[qi] for qi in range(n_q)]
        best_sum = np.zeros((n_q, n_r), dtype=np.float64)
        threads = max(1, min(match_threads(), n_r))
        group = max(1, min(_MATCH_GROUP_FLOATS // (r_regions.shape[1] * r_regions.shape[2]), -(-n_r // threads)))
        groups = [(g, min(n_r, g + group)) for g in range(0, n_r, group)]
        with _single_threaded_blas():
            if threads == 1 or len(groups) == 1:
                for g_start, g_stop in groups:
                    _match_group(kept, r_regions, g_start, g_stop, best_sum)
            else:
                with ThreadPoolExecutor(max_workers=threads) as pool:
                    list(pool.map(lambda g: _match_group(kept, r_regions, g[0], g[1], best_sum), groups))
        counts = np.array([k.shape[0] for k in kept], dtype=np.float64)
        return (best_sum / counts[:, None]).astype(np.float32)


def _match_group(kept: list[np.ndarray], r_regions: np.ndarray, g_start: int, g_stop: int,
                 best_sum: np.ndarray) -> None:
    """Add sum_i max_j <Q_i, P_j> for every query and references g_start..g_stop-1 into best_sum[:, group].

    ``kept``: per query float32 [K_q, 32]; ``r_regions`` float32 [n_r, R, 32]; ``best_sum`` float64 [n_q, n_r]
    (threads write disjoint column ranges).
    """
    r, d = r_regions.shape[1], r_regions.shape[2]
    ref_t = np.ascontiguousarray(r_regions[g_start:g_stop].reshape(-1, d).T)  # [32, g R]
    for qi, regions in enumerate(kept):
        for row in range(0, regions.shape[0], _MATCH_ROWS):
            rows = regions[row: row + _MATCH_ROWS]
            block = max(1, _MATCH_BLOCK_FLOATS // (rows.shape[0] * r))
            for start in range(0, g_stop - g_start, block):
                stop = min(g_stop - g_start, start + block)
                products = rows @ ref_t[:, start * r: stop * r]  # [k, b R]
                best = products.reshape(rows.shape[0], stop - start, r).max(axis=2)  # [k, b]
                best_sum[qi, g_start + start: g_start + stop] += best.sum(axis=0, dtype=np.float64)


def match_threads() -> int:
    """Return the matcher's thread count: numba's setting (hbvpr's ``--threads``), else the CPU count."""
    try:
        import numba
    except ImportError:
        return usable_cpus()
    return int(numba.get_num_threads())


@contextmanager
def _single_threaded_blas():
    """Hold BLAS at one thread (threadpoolctl, when installed): the matcher parallelises over references itself.

    Multi-threaded OpenBLAS on these small products is slower, and collapses on a loaded CPU (measured 4 ms
    vs 25-70 ms per pair at 512 px with two busy cores).
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1, user_api="blas"):
        yield


def create(variant: str = "authors", size_px: int | None = None) -> CohogDescriber:
    """Return the CoHOG describer: "authors" (method CoHOG, ET 0.5) or "vprbench" (CoHOG-vprbench, ET 0.4).

    The image side is 512 px unless ``size_px`` is given or the variant carries it as a suffix
    (``"authors-256"``: the paper's 256x256 parameters, 225 regions; named ``CoHOG-256``).
    """
    base, _, suffix = str(variant).partition("-")
    if suffix:
        if not suffix.isdigit() or size_px is not None:
            raise HbvprError(f"unknown CoHOG variant {variant!r}; choose authors, vprbench, or e.g. authors-256")
        size_px = int(suffix)
    size_px = 512 if size_px is None else int(size_px)
    if base == "authors":
        name, threshold = "CoHOG", 0.5
    elif base == "vprbench":
        name, threshold = "CoHOG-vprbench", 0.4
    else:
        raise HbvprError(f"unknown CoHOG variant {variant!r}; choose one of {', '.join(VARIANTS)} (optionally -256)")
    if size_px != 512:
        name = f"{name}-{size_px}"
    return CohogDescriber(name, CohogConfig(size_px=size_px, entropy_threshold=threshold))
