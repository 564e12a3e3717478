"""The registration point cloud of one sensor pair: corresponding joint positions over time.

Correspondences are known (same joint, same instant), so the cloud is a list of pairs
``(p in the source camera, q in the target camera, weight)``. Its size is bounded per cell:
at most ``per_cell`` pairs per joint per ``cell_m`` cube of the target frame, kept as a
uniform random sample of every pair that fell in the cell (reservoir sampling). A user who
stands still therefore fills a few cells instead of washing out the places visited earlier,
the samples of a cell still span the whole time spent there (so the sensor's slowly varying
errors average out), and memory stays bounded by the capacity, not by the run time or the
space covered (a cell whose pairs were all replaced is forgotten).
"""

from __future__ import annotations

import numpy as np

__all__ = ["PairCloud"]


class PairCloud:
    """Bounded cloud of corresponding points (see the module doc).

    capacity: total pairs kept; when every slot is used the slot written longest ago is
    reused. cell_m: edge of the cells (m). per_cell: pairs kept per (joint, cell).
    """

    def __init__(
        self, capacity: int = 40_000, cell_m: float = 0.2, per_cell: int = 6, seed: int = 0
    ):
        if capacity < 1 or per_cell < 1 or not cell_m > 0:
            raise ValueError("PairCloud: capacity and per_cell must be >= 1 and cell_m > 0")
        self.capacity, self.cell_m, self.per_cell = capacity, cell_m, per_cell
        self._rng = np.random.default_rng(seed)
        self._p = np.zeros((capacity, 3))
        self._q = np.zeros((capacity, 3))
        self._w = np.zeros(capacity)
        self._joint = np.zeros(capacity, dtype=np.int8)
        self._t_ns = np.zeros(capacity, dtype=np.int64)
        self._clear_index()

    def _clear_index(self) -> None:
        self._n = 0
        self._next_reuse = 0
        # (joint, cell) -> the slots of its pairs (a list: at most per_cell, and a tenth of a
        # deque's memory; a cell is dropped with its last pair, see _allocate)
        self._cells: dict[tuple[int, int, int, int], list[int]] = {}
        self._seen: dict[tuple[int, int, int, int], int] = {}
        self._slot_cell: list[tuple[int, int, int, int] | None] = [None] * self.capacity
        self.added = 0

    def __len__(self) -> int:
        return self._n

    @property
    def cell_count(self) -> int:
        """The (joint, cell) pairs indexed: those holding a pair, so at most ``capacity``."""
        return len(self._cells)

    def clear(self) -> None:
        self._clear_index()

    def _allocate(self) -> int:
        if self._n < self.capacity:
            self._n += 1
            return self._n - 1
        slot = self._next_reuse
        self._next_reuse = (slot + 1) % self.capacity
        cell = self._slot_cell[slot]
        if cell is not None:
            ring = self._cells[cell]
            ring.remove(slot)
            if not ring:
                # the cell's last pair is gone: forget the cell (its count too, so a later
                # visit samples it afresh), or the index grows with every cell ever visited
                del self._cells[cell], self._seen[cell]
        return slot

    def add(self, p: np.ndarray, q: np.ndarray, w: np.ndarray, joints: np.ndarray, t_ns: int):
        """Add pairs. p, q: (n, 3) m in the source and target frames; w: (n,) weights > 0;
        joints: (n,) joint ids; t_ns: the instant they were seen (mesh ns)."""
        cells = np.floor(np.asarray(q) / self.cell_m).astype(np.int64)
        draws = self._rng.random(len(p))
        for i in range(len(p)):
            key = (int(joints[i]), int(cells[i, 0]), int(cells[i, 1]), int(cells[i, 2]))
            ring = self._cells.get(key)
            if ring is None:
                ring = self._cells[key] = []
            seen = self._seen[key] = self._seen.get(key, 0) + 1
            if len(ring) >= self.per_cell:
                # Reservoir sampling: the k-th pair of a full cell replaces one of its slots
                # with probability per_cell / k, so the cell keeps a uniform sample over time.
                k = int(draws[i] * seen)
                if k >= self.per_cell:
                    continue
                slot = ring[k]
            else:
                slot = self._allocate()
                # the slot reused may have been this very cell's last pair: index it again
                ring = self._cells.setdefault(key, ring)
                self._seen.setdefault(key, seen)
                ring.append(slot)
            self._slot_cell[slot] = key
            self._p[slot], self._q[slot] = p[i], q[i]
            self._w[slot], self._joint[slot], self._t_ns[slot] = w[i], joints[i], t_ns
        self.added += len(p)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P (n, 3), Q (n, 3), w (n,), joints (n,)): copies of the filled part."""
        n = self._n
        return self._p[:n].copy(), self._q[:n].copy(), self._w[:n].copy(), self._joint[:n].copy()

    def times(self) -> np.ndarray:
        """(n,) when each pair was seen (mesh ns), in the order of :meth:`arrays`."""
        return self._t_ns[: self._n].copy()
