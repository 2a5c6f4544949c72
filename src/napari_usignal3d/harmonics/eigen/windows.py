"""Windows of the spectrum-slicing solver: one shift each, cuts in spectral gaps.

A *window* (:class:`Window`) has a shift ``sigma``, its own factorisation of
``W - sigma A`` and its own block Lanczos process (:mod:`.lanczos`).  It runs until every
eigenvalue from the previous cut up to ``sigma`` has converged (Lanczos residual
``<= tol |theta|``) and a spectral gap has converged above ``sigma``; the next cut is placed
in the middle of the widest gap high in the converged range -- never inside a cluster
narrower than half the local mean spacing, so exact ``(2l+1)``-fold multiplets of a sphere
are not split (a window grows until a gap converges).  The window keeps the converged pairs
between its two cuts, after one Rayleigh-Ritz step (``H V = G V diag(w)``) that makes them
``A``-orthonormal to ~1e-15 again, and the next shift goes about one convergence radius
above the cut.

A worker (:func:`run_windows`, :class:`WindowSequence`) runs consecutive windows from its
first shift upwards and checks every one by inertia (:mod:`.checks`): the kept eigenvalues
below ``sigma`` must be exactly as many as the factorisation counts.  A window whose count
disagrees is extended until it covers the previous shift and recounted over
``[sigma_prev, sigma)`` with its own pairs; a remaining disagreement raises
:class:`~napari_usignal3d.harmonics.eigen.EigenSolverError`.  The first window of a worker
above the bottom chooses its lower cut in a converged gap below its shift, counts the
eigenvalues below that cut by inertia (its first column) and sends both to the worker below,
which ends exactly there (:mod:`.workers`).

References
----------
.. [1] C. Campos and J. E. Roman, "Strategies for spectrum slicing based on restarted Lanczos
   methods", Numer. Algorithms 60(2), 279-295 (2012). doi:10.1007/s11075-012-9564-z
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

import numpy as np
import scipy.linalg as sla

from napari_usignal3d.harmonics.eigen.checks import check_columns, check_inertia
from napari_usignal3d.harmonics.eigen.errors import EigenSolverError
from napari_usignal3d.harmonics.eigen.lanczos import BlockLanczos
from napari_usignal3d.harmonics.eigen.problem import Job, SlicingProblem, WorkerResult, WorkerStats
from napari_usignal3d.harmonics.eigen.vectors import fmul, normalise_columns

__all__ = ["choose_cut", "classify", "Window", "WindowSequence", "run_windows"]

_T = TypeVar("_T")


def _known(value: _T | None, what: str) -> _T:
    """``value``, or a clear internal error where it is read before it is known."""
    if value is None:
        raise RuntimeError(f"internal error in the slicing solver: {what} is not known yet")
    return value


def choose_cut(
    lam_up: np.ndarray, lo: float, hi: float, min_gap: float
) -> tuple[float | None, float]:
    """Middle of the widest gap between consecutive converged eigenvalues, inside ``[lo, hi]``.

    Returns ``(cut, gap)``, or ``(None, gap)`` when no gap there is at least ``min_gap`` wide
    (the range sits inside a cluster, e.g. a sphere's multiplet).
    """
    v = np.sort(lam_up)
    if len(v) < 2:
        return None, 0.0
    gaps = np.diff(v)
    mids = 0.5 * (v[1:] + v[:-1])
    g = np.where((mids >= lo) & (mids <= hi), gaps, -1.0)
    i = int(np.argmax(g))
    if g[i] < 0 or g[i] < min_gap:
        return None, float(max(g[i], 0.0))
    return float(mids[i]), float(g[i])


def classify(
    th: np.ndarray, res: np.ndarray, sigma: float, tol: float, radius: float = np.inf
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Eigenvalues of Ritz values, converged mask, distance to sigma, convergence radius.

    The convergence radius ``rho`` is the distance from ``sigma`` to the nearest Ritz value
    that has not converged (at most ``radius``): every eigenvalue closer to ``sigma`` has.
    """
    conv = res <= tol * np.abs(th)
    lam = sigma + 1.0 / th
    dist = np.abs(lam - sigma)
    rho = float(dist[~conv].min()) if (~conv).any() else np.inf
    rho = min(rho, radius)
    return lam, conv, dist, rho


class Window:
    """One shift: its factorisation, its Lanczos process, its cuts and the pairs it keeps.

    Parameters
    ----------
    problem : SlicingProblem
    sigma : float
        The shift (the factorisation may move it slightly, see :attr:`sigma`).
    lo : float or None
        The lower cut (the previous window's upper cut; ``-inf`` at the bottom of the
        spectrum; None for the first window of a worker above the bottom, which chooses it).
    upper : (cut, count) or None
        The lower end of the worker above, where this worker must end, if known.
    n_known : int or None
        Pairs below ``lo`` (None while ``lo`` is still to be chosen).
    vec_per_pair : float
        Lanczos vectors per converged pair in the previous window: where to check first.
    rng, start, buffer
        Passed to :class:`~napari_usignal3d.harmonics.eigen.lanczos.BlockLanczos`.
    check_stop : callable, optional
        Called before every Lanczos step; raises to abandon the window (a cancel).
    tail : int, optional
        The last window of the last worker: the pairs still wanted above ``lo``.  Its shift
        lies in the middle of them; it converges until that many pairs and a gap above them
        have, and cuts in that gap instead of high up in its converged range (no pairs beyond
        the ``k``-th are computed for nothing).

    The life cycle (driven by :class:`WindowSequence`): :meth:`converge`, then, only after an
    inertia mismatch, :meth:`extend_below`; :meth:`count` for the inertia check; :meth:`keep`;
    :meth:`seed_block` for the next window.
    """

    def __init__(
        self,
        problem: SlicingProblem,
        sigma: float,
        *,
        lo: float | None,
        upper: tuple[float, int] | None,
        n_known: int | None,
        vec_per_pair: float,
        rng: np.random.Generator,
        start: np.ndarray | None = None,
        buffer: np.ndarray | None = None,
        check_stop: Callable[[], None] | None = None,
        tail: int | None = None,
    ):
        P = self.problem = problem
        self.tail = tail if lo is not None and upper is None else None
        self.check_stop = check_stop
        ts = time.perf_counter()
        self.fac = P.factorise(sigma)
        self.sigma = sigma = self.fac.sigma
        self._t0 = time.perf_counter()
        self.t_factor = self._t0 - ts
        self.t_lanczos = 0.0
        self.lz = BlockLanczos(self.fac, P.mp, P.block, P.cap, rng, start=start, buffer=buffer)
        self._lo = lo
        self.chooses_lower_cut = lo is None  # first window of a worker above the bottom
        # the worker above's lower cut (+inf while unknown): where a final window ends
        self.upper_cut = upper[0] if upper is not None else np.inf
        # how far below / above sigma the converged range must reach
        if lo is None:  # first window of an upper worker: any lower cut in a gap below sigma
            self.lower_need = 0.45 * min(P.window, P.k) * P.spacing
        else:
            self.lower_need = sigma - (lo if np.isfinite(lo) else 0.0)
        self.final = self.upper_cut - sigma < 1.5 * self.lower_need + 4 * P.spacing
        self.upper_need = (self.upper_cut - sigma) if self.final else 0.0
        if self.tail is not None:  # centred on the pairs wanted: as far above as below
            self.upper_need = self.lower_need
        self.radius = 1.7 * max(self.lower_need, self.upper_need) + 4 * P.spacing
        # First Ritz check where the previous windows suggest convergence; later ones where the
        # growth of the convergence radius per Lanczos vector predicts it (each check costs a
        # dense eigh of T).
        if n_known is not None:
            expect_pairs = max(self.fac.n_below - n_known, 1)
        else:
            expect_pairs = int(0.45 * min(P.window, P.k))
        b = P.block
        self.next_check = min(P.cap, max(2 * b, int(0.95 * vec_per_pair * expect_pairs) // b * b))
        self.history: list[tuple[int, float]] = []
        # the latest Ritz check (see _ritz): eigenvalues, Ritz coefficients, converged mask
        # and convergence radius
        self._lam: np.ndarray | None = None
        self._Y: np.ndarray | None = None
        self._ok: np.ndarray | None = None
        self.rho = 0.0
        self._cut: float | None = None
        self.gap: float | None = None
        self.low_cut: float | None = None

    @property
    def lam(self) -> np.ndarray:
        """Eigenvalues of the Ritz pairs of the latest Ritz check."""
        return _known(self._lam, "the Ritz values (no Ritz check yet)")

    @property
    def Y(self) -> np.ndarray:
        """Ritz coefficients (in the Lanczos basis) of the latest Ritz check."""
        return _known(self._Y, "the Ritz vectors (no Ritz check yet)")

    @property
    def ok(self) -> np.ndarray:
        """Which Ritz pairs of the latest check converged inside the convergence radius."""
        return _known(self._ok, "the converged Ritz pairs (no Ritz check yet)")

    @property
    def lo(self) -> float:
        """The lower cut: this window keeps the pairs in ``[lo, cut)``."""
        return _known(self._lo, "the lower cut of the window")

    @lo.setter
    def lo(self, value: float) -> None:
        self._lo = value

    @property
    def cut(self) -> float:
        """The upper cut, in a converged spectral gap (known once :meth:`converge` returned)."""
        return _known(self._cut, "the upper cut of the window (not converged yet)")

    @cut.setter
    def cut(self, value: float) -> None:
        self._cut = value

    # -- convergence ----------------------------------------------------------------------------

    def _ritz(self, radius: float) -> None:
        """Ritz pairs within ``radius`` of sigma and which of them have converged."""
        th, self._Y, res = self.lz.ritz(radius)
        self._lam, conv, dist, self.rho = classify(th, res, self.sigma, self.problem.tol, radius)
        self._ok = conv & (dist < self.rho)  # converged, inside the convergence radius

    def _lower_cut(self, inside: np.ndarray, mean_gap: float) -> float | None:
        """A cut in a converged gap below sigma (first window of an upper worker)."""
        sigma, rho = self.sigma, self.rho
        below = np.append(inside[inside < sigma], sigma - rho)
        for frac in (0.6, 0.3):
            low_cut, _ = choose_cut(
                below, sigma - rho, sigma - frac * rho, max(0.5 * mean_gap, 1e-6 * abs(sigma))
            )
            if low_cut is not None:
                return low_cut
        return None

    def _upper_cut(self, lam_c: np.ndarray, mean_gap: float) -> tuple[float | None, float]:
        """A cut in a converged gap above sigma, preferably high up (less converged work
        thrown away); the search widens when no real gap is there (a sphere multiplet spans
        the range)."""
        sigma, rho = self.sigma, self.rho
        if not np.isfinite(rho):  # the whole space converged (tiny problems)
            return float(self.lam.max()) + self.problem.spacing, np.inf
        for frac in (0.8, 0.6, 0.3):
            cut, gap = choose_cut(
                lam_c, sigma + frac * rho, sigma + rho, max(0.5 * mean_gap, 1e-6 * abs(sigma + rho))
            )
            if cut is not None:
                break
        return cut, gap

    def _find_cuts(self) -> tuple[bool, np.ndarray | None]:
        """After a Ritz check: set :attr:`cut` (and :attr:`low_cut`) where the converged range
        allows.  Returns whether the range below sigma is covered, and the converged
        eigenvalues above sigma (None unless searched)."""
        sigma, rho, P = self.sigma, self.rho, self.problem
        inside = self.lam[self.ok]
        mean_gap = np.ptp(inside) / max(len(inside) - 1, 1) if len(inside) else 0.0
        covered = rho > 1.02 * self.lower_need + 1e-6 * P.spacing
        self._cut = self.gap = self.low_cut = None
        if covered and self.chooses_lower_cut:
            self.low_cut = self._lower_cut(inside, mean_gap)
            covered = self.low_cut is not None
        lam_c = None
        if covered and self.final:
            if rho > 1.02 * self.upper_need + 1e-6 * P.spacing:
                self._cut, self.gap = self.upper_cut, np.nan
        elif covered:
            # sigma + rho bounds the converged region: nothing lies between the top
            # converged eigenvalue and it, so it closes a (lower bound of a) gap too.
            lam_c = np.append(inside[inside > sigma], sigma + rho)
            if self.tail is not None:
                self._cut, self.gap = self._tail_cut(inside, mean_gap)
            if self._cut is None and (self.tail is None or rho >= self.radius):
                # (a tail window: the pairs wanted lie beyond the radius -- the local spacing
                # was underestimated -- and never converge here; an ordinary cut, the next
                # window takes the rest)
                self._cut, self.gap = self._upper_cut(lam_c, mean_gap)
        return covered, lam_c

    def _tail_cut(self, inside: np.ndarray, mean_gap: float) -> tuple[float | None, float]:
        """A cut in a converged gap above the :attr:`tail`-th pair above ``lo`` (None until
        that pair and a gap above it have converged)."""
        top = self.sigma + self.rho
        above = np.sort(inside[inside >= self.lo])
        tail = _known(self.tail, "the pairs the last window wants")
        if len(above) < tail:
            return None, 0.0
        vals = np.append(above, top)
        return choose_cut(vals, above[tail - 1], top, max(0.5 * mean_gap, 1e-6 * abs(top)))

    def _plan_next_check(self, covered: bool) -> None:
        """Next Ritz check where the radius, extrapolated per Lanczos vector, reaches its
        target (at least one block, at most 40 % more vectors)."""
        lz, rho, b = self.lz, self.rho, self.problem.block
        if not covered:
            target = 1.05 * max(self.lower_need, self.upper_need) + 2 * self.problem.spacing
        else:
            target = 1.15 * rho
        self.history.append((lz.j, rho))
        grow = 0.15 * lz.j
        if len(self.history) >= 2 and np.isfinite(rho):
            (j0, r0), (j1, r1) = self.history[-2], self.history[-1]
            if r1 > r0:
                grow = 1.1 * (target - r1) * (j1 - j0) / (r1 - r0)
        grow = min(max(grow, 2 * b), 0.4 * lz.j)
        self.next_check = lz.j + max(b, int(grow) // b * b)

    def _grow(self) -> bool:
        """Double the Lanczos storage (up to the hard cap) when full; False when it cannot."""
        lz = self.lz
        return lz.grow(min(self.problem.hard_cap, 2 * lz.cap))

    def converge(self) -> None:
        """Lanczos steps and Ritz checks until the cuts are found.

        Raises
        ------
        EigenSolverError
            When the Lanczos storage reaches its hard cap before a cut converged.
        """
        lz = self.lz
        while True:
            if self.check_stop is not None:
                self.check_stop()
            lz.step()
            if lz.j < self.next_check and not lz.full:
                continue
            self._ritz(self.radius)
            covered, lam_c = self._find_cuts()
            if self._cut is not None:
                break
            if lz.full and self._grow():
                continue
            if lz.full:
                if lam_c is not None:  # covered, not final, no wide gap: the widest one above
                    self._cut, self.gap = choose_cut(lam_c, self.sigma, self.sigma + self.rho, 0.0)
                if self._cut is None:
                    raise EigenSolverError(
                        f"spectrum slicing did not converge near sigma = {self.sigma:.6g}"
                        f" ({lz.j} Lanczos vectors)"
                    )
                break
            self._plan_next_check(covered)
        self.t_lanczos = time.perf_counter() - self._t0

    def extend_below(self, sigma_prev: float) -> None:
        """After an inertia mismatch: run on until the converged range covers the previous
        shift, then make ``[sigma_prev, cut)`` this window's range."""
        radius = 1.3 * (self.sigma - sigma_prev)
        while not self.rho > 1.02 * (self.sigma - sigma_prev):
            if self.lz.full and not self._grow():
                break
            if self.check_stop is not None:
                self.check_stop()
            self.lz.step()
            self._ritz(radius)
        self.lo = sigma_prev
        if not self.sigma < self.cut < self.sigma + self.rho:
            self.cut = self.sigma + 0.5 * self.rho

    # -- results --------------------------------------------------------------------------------

    def count(self, lo: float, hi: float) -> int:
        """Converged eigenvalues of this window in ``[lo, hi)``."""
        return int(np.count_nonzero(self.ok & (self.lam >= lo) & (self.lam < hi)))

    def keep(self, X: np.ndarray, first: int) -> tuple[np.ndarray, float | None]:
        """Write the pairs in ``[lo, cut)`` into ``X`` from column ``first`` on (at most up to
        column ``k``), in the original vertex order, A-normalised.

        Returns the indices of the kept Ritz pairs (ascending eigenvalues; their eigenvalues in
        :attr:`lam` are updated by the Rayleigh-Ritz step) and the orthogonality
        ``|X^T A X - I|`` before that step (None when nothing was written).
        """
        lam = self.lam
        sel = np.flatnonzero(self.ok & (lam >= self.lo) & (lam < self.cut))
        sel = sel[np.argsort(lam[sel], kind="stable")]
        room = max(0, min(len(sel), self.problem.k - first))
        orth = self._write(X, first, sel[:room]) if room else None
        return sel, orth

    def _write(self, X: np.ndarray, first: int, idx: np.ndarray) -> float:
        P, lz, room = self.problem, self.lz, len(idx)
        Xs = lz.vectors(self.Y[:, idx], scaled=True)  # A^(1/2) x, Fortran order
        G = Xs.T @ Xs  # = X^T A X
        Xw = Xs
        Xw /= lz.s[:, None]
        del Xs
        orth = float(np.abs(G - np.eye(room)).max())
        if orth > 1e-12:
            # The Lanczos basis is only semi-orthogonal: a Rayleigh-Ritz step on the kept
            # Ritz vectors, H V = G V diag(w) with V^T G V = I, makes them A-orthonormal
            # eigenvector approximations again (an orthonormalisation alone would mix
            # pairs at the 1e-8 level, a large relative residual for the smallest ones).
            # In column chunks: at 100k vertices each full temporary is ~130 MB.
            H = np.empty((room, room))
            for c0 in range(0, room, 64):
                Xc = np.ascontiguousarray(Xw[:, c0 : c0 + 64])  # sparse @ dense: C order
                H[:, c0 : c0 + 64] = Xw.T @ (P.Wp @ Xc)
            del Xc
            wr, V = sla.eigh(0.5 * (H + H.T), 0.5 * (G + G.T), check_finite=False)
            Xw = fmul(Xw, V)
            self.lam[idx] = wr
        for c in range(room):  # column by column: faster than one fancy take
            np.take(Xw[:, c], P.iperm, out=X[:, first + c])
        normalise_columns(X[:, first : first + room], P.m)
        return orth

    def seed_block(self) -> np.ndarray | None:
        """The best Ritz vectors just above the cut, not kept: the next window's start."""
        above = np.flatnonzero(self.lam >= self.cut)
        above = above[np.argsort(self.lam[above])][: self.problem.block // 2]
        return self.lz.vectors(self.Y[:, above]) if len(above) else None

    def record(self, first: int, pairs: int, worker: int) -> dict:
        """This window's entry in the diagnostics."""
        return {
            "sigma": self.sigma,
            "cut_low": float(self.lo),
            "cut_high": float(self.cut),
            "pairs": pairs,
            "first": first,
            "lanczos_vectors": self.lz.j,
            "radius": self.rho,
            "gap": self.gap,
            "n_below": self.fac.n_below,
            "worker": worker,
        }


class WindowSequence:
    """One worker's windows, from its first shift upwards, and the state between them.

    Worker 0 starts at the bottom of the spectrum.  Any other worker starts with a shift at
    its split point, chooses its lower cut in a spectral gap below that shift, counts the
    eigenvalues below the cut by inertia (its global column offset) and sends both to the
    worker below, which stops exactly there.  The last worker stops at ``k`` pairs.
    """

    def __init__(self, job: Job, problem: SlicingProblem, X: np.ndarray):
        self.job, self.problem, self.X = job, problem, X
        self.rng = np.random.default_rng(job.seed)
        self.lam: list[float] = []  # this worker's kept eigenvalues
        self.windows: list[dict] = []
        # global index of this worker's first pair and the previous cut (None: to be chosen);
        # an extension's worker 0 starts where the pairs known before end
        start = job.lower_end if job.first and job.lower_end is not None else (-np.inf, 0)
        self._offset = int(start[1]) if job.first else None
        self.cut = float(start[0]) if job.first else None
        self.upper: tuple[float, int] | None = None  # (cut, count) of the worker above
        self.sigma_prev: float | None = None
        self.vec_per_pair = 2.0  # Lanczos vectors per pair in [lo, sigma], learnt
        self.start_block: np.ndarray | None = None
        self.buffer: np.ndarray | None = None  # Lanczos storage, reused from window to window
        self.tail: int | None = None  # pairs the last window of the last worker wants
        self.stats = WorkerStats()

    @property
    def offset(self) -> int:
        """Global index of this worker's first pair (counted once its lower cut is chosen)."""
        return _known(self._offset, "the column offset of the worker")

    @property
    def n_kept(self) -> int:
        """Global index after this worker's last kept pair."""
        return self.offset + len(self.lam)

    def _fetch_upper(self, block: bool) -> None:
        if self.upper is None:
            self.upper = self.job.receive_upper_end(block)

    def _open(self, sigma: float) -> Window:
        win = Window(
            self.problem,
            sigma,
            lo=self.cut,
            upper=self.upper,
            n_known=None if self._offset is None else self.n_kept,
            vec_per_pair=self.vec_per_pair,
            rng=self.rng,
            start=self.start_block,
            buffer=self.buffer,
            check_stop=self.job.check_stop if self.job.stop is not None else None,
            tail=self.tail,
        )
        self.buffer = None
        self.stats.t_factor_s += win.t_factor
        return win

    def _open_lower_end(self, win: Window) -> None:
        """This worker's lower end: count below the cut by inertia, tell the worker below."""
        lo = win.lo = _known(win.low_cut, "the lower cut chosen below sigma")
        ts = time.perf_counter()
        offset = self._offset = self.problem.count_below(lo)
        self.stats.t_factor_s += time.perf_counter() - ts
        self.job.send_lower_end(lo, offset)

    def _check_count(self, win: Window) -> None:
        """Sylvester: the kept eigenvalues below sigma are exactly as many as counted."""
        n_below = self.n_kept + win.count(win.lo, win.sigma)
        if n_below != win.fac.n_below and self.sigma_prev is not None:
            # Count mismatch: extend this window until it covers the previous shift, then count
            # [sigma_prev, sigma) with this window's pairs alone (everything below sigma_prev
            # is already verified).  The previous window's pairs above sigma_prev are dropped.
            win.extend_below(self.sigma_prev)
            self.lam = [v for v in self.lam if v < self.sigma_prev]
            n_below = self.n_kept + win.count(win.lo, win.sigma)
            prev = self.windows[-1]
            prev["cut_high"] = win.lo
            prev["pairs"] = len(self.lam) - prev["first"] + self.offset
        check_inertia(
            win.fac.n_below,
            n_below,
            f"inertia check failed at sigma = {win.sigma:.6g}",
        )

    def _meet_upper(self, win: Window) -> None:
        """End at the worker above's lower cut once this window reaches it."""
        job = self.job
        # The worker above may have chosen its lower cut by now; near it, wait for it.
        if not job.last and self.upper is None and win.cut + 3.2 * win.rho > job.split_next:
            self._fetch_upper(block=True)
        if self.upper is not None and win.cut >= self.upper[0]:
            if self.upper[0] <= win.lo:
                raise EigenSolverError("slicing workers overlapped; rerun with workers=1")
            win.cut, win.final = self.upper[0], True

    def _keep(self, win: Window) -> int:
        """Keep the window's pairs and statistics; returns how many pairs it kept."""
        first = self.n_kept
        sel, orth = win.keep(self.X, first)
        t = self.stats
        if orth is not None:
            t.max_window_orth = max(t.max_window_orth, orth)
        self.lam.extend(win.lam[sel].tolist())
        self.start_block = win.seed_block()
        t.max_be = max(t.max_be, win.lz.backward_error)
        t.solves += win.lz.n_solves
        t.reorth += win.lz.n_reorth
        t.reorth_blocks += win.lz.n_reorth_blocks
        t.t_solve_s += win.lz.t_solve
        t.t_reorth_s += win.lz.t_reorth
        t.steps += win.lz.j // win.lz.b
        pairs_lower = win.count(win.lo, win.sigma)
        self.windows.append(win.record(first, len(sel), self.job.index))
        self.vec_per_pair = win.lz.j / max(2 * pairs_lower, 1)
        return len(sel)

    def _final_count(self, cut: float) -> None:
        """All k found, not all counted yet: one inertia-only factorisation at the last cut
        (in a gap; every eigenvalue below it has been kept)."""
        allv = np.asarray(self.lam)
        ts = time.perf_counter()
        fin = self.problem.factorise(cut)
        self.stats.t_factor_s += time.perf_counter() - ts
        check_inertia(
            fin.n_below,
            self.offset + int(np.count_nonzero(allv < fin.sigma)),
            f"final inertia check failed at {fin.sigma:.6g}",
        )
        self.windows.append(
            {
                "sigma": fin.sigma,
                "inertia_only": True,
                "n_below": fin.n_below,
                "worker": self.job.index,
            }
        )

    def _finished(self, win: Window) -> bool:
        """Whether this worker's range is complete (and checked)."""
        if win.final:
            # The worker above starts at this cut: the count below it closes this range.
            upper_cut, upper_count = _known(self.upper, "the lower end of the worker above")
            check_inertia(
                upper_count,
                self.n_kept,
                f"inertia check failed at the cut {upper_cut:.6g} between workers",
                "rerun with workers=1",
            )
            return True
        if self.job.last and win.fac.n_below >= self.problem.k:
            return True  # all below a counted shift are kept: done
        if self.job.last and self.n_kept >= self.problem.k:
            self._final_count(win.cut)
            return True
        return False

    def _next_shift(self, win: Window, n_kept_here: int) -> float:
        """The next window's shift, about one convergence radius above this window's cut."""
        P, cut, lo = self.problem, win.cut, win.lo
        local = (cut - (lo if np.isfinite(lo) else cut - n_kept_here * P.spacing)) / max(
            n_kept_here, 1
        )
        self.buffer = win.lz.buffer
        self.sigma_prev, self.cut = win.sigma, cut
        step = 0.9 * win.rho if np.isfinite(win.rho) else 0.5 * P.window * local
        if self.upper is not None and self.upper[0] - cut < 1.8 * step:
            return 0.5 * (cut + self.upper[0])  # the last window spans [cut, upper cut)
        if self.job.last:
            # Near the end (local spacing estimate): one window centred on what is left, cut
            # just above the k-th pair.
            rest = P.k - self.n_kept
            if (rest + 6) * local < 1.8 * step:
                self.tail = rest
                return cut + 0.5 * (rest + 6) * local
        return cut + step

    def run(self) -> WorkerResult:
        """Run the windows, then check this worker's columns."""
        t_begin, cpu_begin = time.perf_counter(), time.thread_time()
        sigma = self.job.sigma0
        while True:
            self.job.check_stop()
            self._fetch_upper(block=False)
            win = self._open(sigma)
            win.converge()
            self.stats.t_lanczos_s += win.t_lanczos
            ts = time.perf_counter()
            if win.chooses_lower_cut:
                self._open_lower_end(win)
            self._check_count(win)
            self._meet_upper(win)
            n_here = self._keep(win)
            self.stats.t_ritz_s += time.perf_counter() - ts
            self.job.report(len(self.lam))
            if self._finished(win):
                break
            sigma = self._next_shift(win, n_here)
            del win  # the factorisation goes before the next one is made
        # the last window's Lanczos storage and factorisation go before the checks (a polish
        # there needs room for a window's columns)
        del win
        return self._result(t_begin, cpu_begin)

    def _result(self, t_begin: float, cpu_begin: float) -> WorkerResult:
        # Explicit checks of this worker's columns (in parallel with the other workers):
        # Rayleigh quotients, residuals, A-orthogonality at the seams between its windows.
        ts = time.perf_counter()
        lam, res, seam_max = check_columns(
            self.problem, self.X, self.windows, self.offset, self.n_kept
        )
        t_end = time.perf_counter()
        return WorkerResult(
            index=self.job.index,
            offset=self.offset,
            lam=lam.tolist(),
            windows=self.windows,
            res=res,
            seam_max=seam_max,
            t_check_s=t_end - ts,
            t_worker_s=t_end - t_begin,
            cpu_worker_s=time.thread_time() - cpu_begin,
            stats=self.stats,
        )


def run_windows(job: Job, problem: SlicingProblem, X: np.ndarray) -> WorkerResult:
    """Run one worker's windows; write its eigenvectors into ``X`` (original vertex order)."""
    return WindowSequence(job, problem, X).run()
