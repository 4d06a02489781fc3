"""Satellite features computed once per map area, for registering a drive log frame after frame.

Per pair, the method runs the satellite tile of every frame through the extractors, although consecutive
frames' tiles overlap almost entirely. Here the map is cut into square blocks on a fixed lattice of feature
cells; each block is run through an extractor once, with a margin of real context around it (so block edges
show no padding), and a frame's features are assembled from the blocks its tile overlaps.

The features of a tile depend on where its pixels fall relative to the network's stride (4 pixels), so a
tile is only ever cut at a lattice point: :meth:`AreaFeatures.snap` moves a prior's position to the nearest
point, at most half a feature cell per axis (0.8 m at the CPU preset). The similarity map is laid around the
snapped centre and carries that centre, so its estimates stay in the local frame exactly.

Lattice: feature cell centres lie at east = (J + 0.5) * f, north = -(I + 0.5) * f (metres in the local
frame, f = ``feature_mpp``, I the row counted southward, J the column); tile centres at multiples of f.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass

import torch

from localizer.config import GeometryConfig
from sequences.satellite_map import SatelliteMap

Extractor = Callable[[torch.Tensor], torch.Tensor]  # (1, 3, P, P) image in [0, 1] -> (1, C, P/4, P/4) features


@dataclass(frozen=True)
class TileFeatures:
    """The satellite features of one tile, as the two stages see them."""

    centre_en: tuple[float, float]  # the tile's (snapped) centre, local east/north metres
    rotation: torch.Tensor | None  # (1, Cr, n, n) the rotation stage's features (None: left out)
    translation: torch.Tensor  # (1, Ct, n, n) the translation stage's features


class BlockFeatures:
    """One extractor's features over a map, block by block, the most recently used blocks kept in memory."""

    def __init__(
        self,
        extractor: Extractor,
        satellite: SatelliteMap,
        geometry: GeometryConfig,
        block_cells: int = 128,
        margin_cells: int = 8,
        max_blocks: int = 9,
    ) -> None:
        if block_cells % 2 or block_cells < geometry.feature_cells:
            raise ValueError(f"block_cells must be even and at least the tile's {geometry.feature_cells} cells, got {block_cells}")
        self.extractor, self.satellite, self.geometry = extractor, satellite, geometry
        self.block_cells, self.margin_cells, self.max_blocks = block_cells, margin_cells, max_blocks
        self._blocks: OrderedDict[tuple[int, int], torch.Tensor] = OrderedDict()
        self.blocks_computed = 0

    def _block(self, bi: int, bj: int) -> torch.Tensor:
        """(C, block_cells, block_cells) features of block (bi, bj): rows I in [bi*Bc, (bi+1)*Bc), same for columns."""
        key = (bi, bj)
        if key in self._blocks:
            self._blocks.move_to_end(key)
            return self._blocks[key]
        bc, mc, f = self.block_cells, self.margin_cells, self.geometry.feature_mpp
        centre = ((bj * bc + bc / 2) * f, -(bi * bc + bc / 2) * f)
        stride = round(f / self.geometry.satellite_mpp)  # satellite pixels per feature cell
        side_px = (bc + 2 * mc) * stride
        tile = self.satellite.cut_tile(centre, side_px, self.geometry.satellite_mpp, allow_outside=True)
        image = torch.from_numpy(tile.image).permute(2, 0, 1)[None].float() / 255.0
        with torch.no_grad():
            feats = self.extractor(image)[0]
        if feats.shape[-1] != bc + 2 * mc:
            raise ValueError(f"the extractor returned {tuple(feats.shape)} for a {side_px}-px block; expected stride {stride}")
        inner = feats[:, mc : mc + bc, mc : mc + bc].contiguous()
        self._blocks[key] = inner
        self.blocks_computed += 1
        while len(self._blocks) > self.max_blocks:
            self._blocks.popitem(last=False)
        return inner

    def cells(self, row0: int, col0: int, n: int) -> torch.Tensor:
        """(1, C, n, n) features of global rows [row0, row0 + n) and columns [col0, col0 + n)."""
        bc = self.block_cells
        rows = []
        for bi in range(math.floor(row0 / bc), math.floor((row0 + n - 1) / bc) + 1):
            r0, r1 = max(row0, bi * bc), min(row0 + n, (bi + 1) * bc)
            parts = []
            for bj in range(math.floor(col0 / bc), math.floor((col0 + n - 1) / bc) + 1):
                c0, c1 = max(col0, bj * bc), min(col0 + n, (bj + 1) * bc)
                parts.append(self._block(bi, bj)[:, r0 - bi * bc : r1 - bi * bc, c0 - bj * bc : c1 - bj * bc])
            rows.append(torch.cat(parts, dim=2))
        return torch.cat(rows, dim=1)[None]


class AreaFeatures:
    """Both stages' satellite features over one map, each block computed once.

    ``rotation`` and ``translation`` map a (1, 3, P, P) satellite image to its (1, C, P/4, P/4) features
    (:meth:`RotationEstimator.satellite_features`, :meth:`TranslationEstimator.satellite_features`).
    """

    def __init__(
        self,
        rotation: Extractor,
        translation: Extractor,
        satellite: SatelliteMap,
        geometry: GeometryConfig,
        block_cells: int = 128,
        margin_cells: int = 8,
    ) -> None:
        if geometry.feature_cells % 2:
            raise ValueError(f"satellite tiles of {geometry.feature_cells} feature cells: per-area features need an even number")
        self.geometry = geometry
        self._rotation = BlockFeatures(rotation, satellite, geometry, block_cells, margin_cells)
        self._translation = BlockFeatures(translation, satellite, geometry, block_cells, margin_cells)

    @property
    def block_side_m(self) -> float:
        """Side of one block's kept features (without its margin), metres."""
        return self._translation.block_cells * self.geometry.feature_mpp

    @property
    def blocks_computed(self) -> int:
        return self._rotation.blocks_computed + self._translation.blocks_computed

    def snap(self, centre_en: tuple[float, float]) -> tuple[float, float]:
        """The lattice point nearest ``centre_en``: where this frame's tile is cut."""
        f = self.geometry.feature_mpp
        return (round(centre_en[0] / f) * f, round(centre_en[1] / f) * f)

    def tile(self, centre_en: tuple[float, float], rotation: bool = True) -> TileFeatures:
        """Features of the tile at the lattice point nearest ``centre_en``; ``rotation=False`` leaves out the
        rotation stage's (where the heading does not come from it), and computes none of its blocks."""
        f, n = self.geometry.feature_mpp, self.geometry.feature_cells
        a, b = round(centre_en[0] / f), round(centre_en[1] / f)
        row0, col0 = -b - n // 2, a - n // 2  # a tile centred on lattice point (a, b) spans n cells around it
        return TileFeatures(
            (a * f, b * f), self._rotation.cells(row0, col0, n) if rotation else None, self._translation.cells(row0, col0, n)
        )
