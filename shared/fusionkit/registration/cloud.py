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

from array import array

import numpy as np

__all__ = ["PairCloud"]

#: Bits per cell coordinate in a packed cell key: +-2^17 cells (of 0.2 m: +-26 km) each way;
#: a point further out shares the outermost cell (the registrar refuses such sensors anyway).
_CELL_BITS = 18
_CELL_OFFSET = 1 << (_CELL_BITS - 1)


def _cell_keys(joints: np.ndarray, q: np.ndarray, cell_m: float) -> np.ndarray:
    """(n,) int64 keys of the (joint, cell) pairs: joint id (< 32) and the three cell
    coordinates of q (n, 3) packed as 5 + 3 x 18 bits."""
    cells = np.floor(q / cell_m)
    cells = np.clip(cells + _CELL_OFFSET, 0, (1 << _CELL_BITS) - 1).astype(np.int64)
    key = joints.astype(np.int64)
    for axis in range(3):
        key = (key << _CELL_BITS) | cells[:, axis]
    return key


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
        self._sample_rng = np.random.default_rng(seed + 1)  # for sample(), apart from add()'s
        # Written through at once (np.full, not np.zeros, whose pages the system hands out
        # only as they are first written): a cloud takes its memory when its pair is first
        # seen, not over the next ten minutes as it fills, so a service's memory after its
        # first minutes is what it keeps (issue 17's soak)
        self._p = np.full((capacity, 3), 0.0)
        self._q = np.full((capacity, 3), 0.0)
        self._w = np.full(capacity, 0.0)
        self._joint = np.full(capacity, 0, dtype=np.int8)
        self._t_ns = np.full(capacity, 0, dtype=np.int64)
        self._clear_index()

    def _clear_index(self) -> None:
        self._n = 0
        self._next_reuse = 0
        # a row's stride: a cell never holds more slots than the cloud has, so a per_cell
        # above the capacity (no cap per cell) needs no larger table (at per_cell 10**6 the
        # table alone took 20 GB)
        cap = self.capacity
        k = self._stride = min(self.per_cell, cap)
        # The index: one row per (joint, cell) holding pairs, in numpy tables, and a dict from
        # the cell's packed key to its row (issue 17: a dict of tuple keys to lists and a
        # second one of counts took 16 MB per full cloud; this takes about 9). A row is freed
        # with its cell's last pair, so at most one per pair, and one more for a new cell
        # while the slot it will take is freed.
        rows = cap + 1
        # array.array, not numpy: the loop below reads and writes them one item at a time,
        # where a numpy scalar costs three times as much
        self._row_of: dict[int, int] = {}
        self._row_key = array("q", bytes(8 * rows))  # row -> its cell's key
        self._row_seen = array("q", bytes(8 * rows))  # pairs that fell in the cell (reservoir)
        self._row_len = array("i", bytes(4 * rows))  # slots the cell holds (<= per_cell)
        self._row_slots = array("i", bytes(4 * rows * k))  # row r: [r * k, r * k + len)
        self._free_rows = array("i", range(rows))  # [rows_used:] are free
        self._rows_used = 0
        self._slot_row = array("i", [-1]) * cap  # slot -> its cell's row, -1: none
        self.added = 0

    def __len__(self) -> int:
        return self._n

    @property
    def cell_count(self) -> int:
        """The (joint, cell) pairs indexed: those holding a pair, so at most ``capacity``."""
        return len(self._row_of)

    def clear(self) -> None:
        self._clear_index()

    def _new_row(self, key: int, seen: int) -> int:
        row = self._free_rows[self._rows_used]
        self._rows_used += 1
        self._row_of[key] = row
        self._row_key[row], self._row_seen[row], self._row_len[row] = key, seen, 0
        return row

    def _allocate(self) -> int:
        """A slot for a new pair: the next unused one, else the one written longest ago
        (taken out of its cell, and the cell forgotten with its last pair, its count too, so
        a later visit samples it afresh: otherwise the index grows with every cell ever
        visited)."""
        if self._n < self.capacity:
            self._n += 1
            return self._n - 1
        slot = self._next_reuse
        self._next_reuse = (slot + 1) % self.capacity
        row = self._slot_row[slot]
        if row >= 0:
            k, n = self._stride, self._row_len[row]
            slots, base = self._row_slots, row * k
            i = next(j for j in range(base, base + n) if slots[j] == slot)
            slots[i] = slots[base + n - 1]  # the order within a cell is no part of the sample
            self._row_len[row] = n - 1
            if n == 1:
                del self._row_of[self._row_key[row]]
                self._rows_used -= 1
                self._free_rows[self._rows_used] = row
            self._slot_row[slot] = -1
        return slot

    def add(self, p: np.ndarray, q: np.ndarray, w: np.ndarray, joints: np.ndarray, t_ns: int):
        """Add pairs. p, q: (n, 3) m in the source and target frames; w: (n,) weights > 0;
        joints: (n,) joint ids; t_ns: the instant they were seen (mesh ns)."""
        keys = _cell_keys(np.asarray(joints), np.asarray(q), self.cell_m).tolist()
        draws = self._rng.random(len(p))
        row_of, per_cell, stride = self._row_of, self.per_cell, self._stride
        row_seen, row_len, row_slots = self._row_seen, self._row_len, self._row_slots
        written: dict[int, int] = {}  # slot -> the pair (row of p, q) it takes
        for i, key in enumerate(keys):
            row = row_of.get(key)
            if row is None:
                row = self._new_row(key, 0)
            seen = row_seen[row] + 1
            row_seen[row] = seen
            if row_len[row] >= per_cell:
                # Reservoir sampling: the k-th pair of a full cell replaces one of its slots
                # with probability per_cell / k, so the cell keeps a uniform sample over time.
                k = int(draws[i] * seen)
                if k >= per_cell:
                    continue
                slot = row_slots[row * stride + k]
            else:
                slot = self._allocate()
                if row_of.get(key) != row:  # the slot reused was this very cell's last pair
                    row = self._new_row(key, seen)
                n = row_len[row]
                row_slots[row * stride + n] = slot
                row_len[row] = n + 1
                self._slot_row[slot] = row
            written[slot] = i  # a slot written twice in one call keeps the later pair
        if written:  # the pairs' data in one go
            slots = np.fromiter(written.keys(), np.int64, len(written))
            rows = np.fromiter(written.values(), np.int64, len(written))
            self._p[slots], self._q[slots] = np.asarray(p)[rows], np.asarray(q)[rows]
            self._w[slots], self._joint[slots] = np.asarray(w)[rows], np.asarray(joints)[rows]
            self._t_ns[slots] = t_ns
        self.added += len(p)

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(P (n, 3), Q (n, 3), w (n,), joints (n,)): copies of the filled part."""
        n = self._n
        return self._p[:n].copy(), self._q[:n].copy(), self._w[:n].copy(), self._joint[:n].copy()

    def sample(
        self, n: int
    ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]:
        """At most ``n`` of the pairs, a uniform sample without replacement (every pair while
        the cloud holds no more), as copies: ((P, Q, w, joints) as :meth:`arrays`, their
        times as :meth:`times`), in slot order."""
        if self._n <= n:
            return self.arrays(), self.times()
        rows = np.sort(self._sample_rng.choice(self._n, size=n, replace=False))
        return (self._p[rows], self._q[rows], self._w[rows], self._joint[rows]), self._t_ns[rows]

    def times(self) -> np.ndarray:
        """(n,) when each pair was seen (mesh ns), in the order of :meth:`arrays`."""
        return self._t_ns[: self._n].copy()
