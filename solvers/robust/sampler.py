"""Pattern-aware sampling of complete sub-blocks of a sparse observation pattern.

A minimal problem needs a complete ``r x c`` block (every entry observed). In a full
matrix any ``c`` columns and ``r`` of their rows form one; in a sparse one a random choice
of columns rarely has ``r`` common rows (a real 12 x 12 TDOA pattern with 22 % missing has 3
of its 252 five-column subsets with 9 common rows). :class:`BlockSampler` therefore first
draws the columns uniformly (the full-matrix case, unchanged), and when they have too few
common rows grows a block column by column, each new column drawn among those that keep at
least ``r`` common rows. Before sampling it probes every minimal problem of the model and
draws among those whose blocks exist: one problem alone when its blocks are found
in at least :data:`PRIMARY_RATE` of the probes (the first such one in the model's order
of preference), otherwise all the available ones, in proportion to their prior times their
probe success rate.
"""

from __future__ import annotations

import numpy as np

from ..errors import SolveError
from .model import MinimalProblem

__all__ = ["PRIMARY_RATE", "PROBES", "BlockSampler"]

#: Block-growth probes per minimal problem before sampling.
PROBES = 40
#: The preferred problem is used alone when its blocks are found this often.
PRIMARY_RATE = 0.5


class BlockSampler:
    """Draw complete blocks for a list of minimal problems.

    Parameters
    ----------
    obs : ndarray of bool, shape (m, n)
        Entries that may be used.
    problems : list of MinimalProblem
        The model's problems, preferred first.
    seed : int
        Randomness of the probes (the sampling itself uses the generator passed to
        :meth:`draw`).

    Attributes
    ----------
    active : list of MinimalProblem
        Problems drawn from.
    weights : ndarray
        Their drawing probabilities.
    rates : dict
        Probe success rate of each problem.
    largest : dict
        For each problem, the most common receivers found for its number of senders.

    Raises
    ------
    SolveError
        When no problem has a complete block; the message says what each needs and the
        largest block found.
    """

    def __init__(self, obs: np.ndarray, problems: list[MinimalProblem], seed: int = 0) -> None:
        self.obs = np.asarray(obs, dtype=bool)
        self.problems = list(problems)
        m, n = self.obs.shape
        g = np.random.default_rng(seed)
        self.rates: dict[str, float] = {}
        self.largest: dict[str, int] = {}
        counts = self.obs.sum(axis=0)
        for pb in self.problems:
            ok = 0
            if pb.rows <= m and pb.cols <= n and (counts >= pb.rows).sum() >= pb.cols:
                for _ in range(PROBES):
                    ok += self._grow(pb, g, need=pb.rows)[0] is not None
            self.rates[pb.name] = ok / PROBES
            self.largest[pb.name] = pb.rows if ok else self._largest(pb, g)
        avail = [pb for pb in self.problems if self.rates[pb.name] > 0]
        if not avail:
            raise SolveError(self._missing())
        common = [pb for pb in avail if self.rates[pb.name] >= PRIMARY_RATE]
        self.active = common[:1] if common else avail
        w = np.array([pb.prior * self.rates[pb.name] for pb in self.active])
        self.weights = w / w.sum()
        self.drawn = {pb.name: 0 for pb in self.active}

    @property
    def sample_size(self) -> int:
        """Largest number of measurements in a sample of the active problems."""
        return max(pb.size for pb in self.active)

    def _largest(self, pb: MinimalProblem, g: np.random.Generator) -> int:
        """Most common receivers of ``pb.cols`` columns (best-first growth from every column)."""
        obs = self.obs
        n = obs.shape[1]
        if pb.cols > n:
            return 0
        best = 0
        for c0 in range(n):
            rows = obs[:, c0].copy()
            free = np.ones(n, dtype=bool)
            free[c0] = False
            for _ in range(pb.cols - 1):
                common = np.where(free, obs[rows].sum(axis=0), -1)
                c = int(np.argmax(common))
                free[c] = False
                rows &= obs[:, c]
            best = max(best, int(rows.sum()))
        return best

    def _grow(
        self, pb: MinimalProblem, g: np.random.Generator, need: int
    ) -> tuple[tuple[np.ndarray, np.ndarray] | None, int]:
        """Grow a block of ``pb.cols`` columns keeping ``need`` common rows."""
        obs = self.obs
        n = obs.shape[1]
        cand = np.nonzero(obs.sum(axis=0) >= need)[0]
        if len(cand) < pb.cols:
            return None, 0
        chosen = [int(g.choice(cand))]
        rows = obs[:, chosen[0]].copy()
        free = np.ones(n, dtype=bool)
        free[chosen[0]] = False
        while len(chosen) < pb.cols:
            common = (obs[rows] if rows.any() else obs[:0]).sum(axis=0)
            pool = np.nonzero(free & (common >= need))[0]
            if not len(pool):
                return None, 0
            c = int(g.choice(pool))
            chosen.append(c)
            free[c] = False
            rows &= obs[:, c]
        k = int(rows.sum())
        if k < pb.rows:
            return None, k
        return (np.nonzero(rows)[0], np.sort(np.array(chosen))), k

    def draw(self, g: np.random.Generator) -> tuple[MinimalProblem, np.ndarray, np.ndarray] | None:
        """One sample ``(problem, rows, cols)`` or None when none was found this time."""
        pb = (
            self.active[0]
            if len(self.active) == 1
            else self.active[g.choice(len(self.active), p=self.weights)]
        )
        cand = np.nonzero(self.obs.sum(axis=0) >= pb.rows)[0]
        cols = g.choice(cand, pb.cols, replace=False)
        rows = np.nonzero(self.obs[:, cols].all(axis=1))[0]
        if len(rows) < pb.rows:
            blk, _ = self._grow(pb, g, need=pb.rows)
            if blk is None:
                return None
            rows, cols = blk
        k = min(len(rows), pb.sample_rows) if pb.sample_rows else pb.rows
        self.drawn[pb.name] += 1
        return pb, np.sort(g.choice(rows, k, replace=False)), np.sort(cols)

    def _missing(self) -> str:
        m, n = self.obs.shape
        parts = []
        for pb in self.problems:
            got = self.largest[pb.name]
            k = int((self.obs.sum(axis=0) >= pb.rows).sum())
            if k < pb.cols:
                why = f"only {k} senders have {pb.rows} or more receivers"
            else:
                why = f"at most {got} common receivers found"
            parts.append(
                f"{pb.name} needs {pb.cols} senders observed by the same {pb.rows} receivers "
                f"({why})"
            )
        return (
            f"no solvable minimal problem in this {m} x {n} observation pattern "
            f"({int(self.obs.sum())} of {m * n} entries usable): " + "; ".join(parts)
        )
