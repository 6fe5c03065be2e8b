"""Block Hankel matrices, mosaic (multi-window) data, persistency of excitation, artifact I/O.

The data matrices of DeePC (thesis eq. 4.5): for recorded inputs u (T, m) and outputs y (T, p)
and depth L = t_ini + n, H_L(u) = [Up; Uf] and H_L(y) = [Yp; Yf], where the first t_ini block
rows are the "past" and the last n block rows the "future". Several recorded windows give one
*mosaic* Hankel matrix: each window has its own Hankel block and the columns are concatenated,
so no column straddles a gap between windows.

The artifact is one ``.npz`` (docs/design.md section 7) that loads with ``allow_pickle=False``.
Beside ``Up, Yp, Uf, Yf`` and ``meta`` it may hold ``recorded_<name>`` arrays
(`HankelData.recorded`: what the windows recorded besides the Hankel data, e.g. the joint
positions for a coverage check); readers that do not know them ignore them, and artifacts
without them load as before.
"""

from __future__ import annotations

import json
import math
import zipfile
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from deepc_ros.core.channels import unit_of

ARTIFACT_FORMAT = "deepc_ros.hankel"
ARTIFACT_VERSION = 1
#: Prefix of the optional arrays of `HankelData.recorded` in the .npz.
RECORDED_PREFIX = "recorded_"
#: The Hankel ratio the thesis recommends (Fig. 5.1: sweet spot 2 <= hr_y <= 2.5).
RECOMMENDED_HR_Y = 2.5


class ArtifactError(ValueError):
    """A Hankel artifact that cannot be used: unreadable, corrupt or inconsistent."""


def block_hankel(w: np.ndarray, L: int) -> np.ndarray:
    """Block Hankel matrix of depth L of a signal w (T, q): shape (L*q, T-L+1).

    Column j is ``w[j:j+L].reshape(-1)`` (row-major: the q channels of step j, then of j+1, ...).
    """
    w = np.asarray(w, dtype=float)
    if w.ndim == 1:
        w = w[:, None]
    if w.ndim != 2:
        raise ValueError(f"signal must be (T, q), got shape {w.shape}")
    T, q = w.shape
    L = int(L)
    if L < 1:
        raise ValueError(f"Hankel depth L must be >= 1, got {L}")
    if T < L:
        raise ValueError(f"signal of {T} samples is shorter than the Hankel depth {L}")
    cols = T - L + 1
    # Sliding windows (cols, q, L) -> (cols, L, q) -> (L*q, cols); copy so it owns its memory.
    win = np.lib.stride_tricks.sliding_window_view(w, L, axis=0)
    return np.ascontiguousarray(win.transpose(0, 2, 1).reshape(cols, L * q).T)


def mosaic_hankel(windows: Sequence[np.ndarray], L: int) -> np.ndarray:
    """Columns of the block Hankel matrices of several windows, concatenated in order."""
    if len(windows) == 0:
        raise ValueError("no data windows given")
    return np.concatenate([block_hankel(w, L) for w in windows], axis=1)


def willems_min_length(m: int, L: int, state_dim: int = 0) -> int:
    """Shortest single window that can be persistently exciting of order L + state_dim.

    H_{L+n}(u) has m(L+n) rows and T-(L+n)+1 columns; full row rank needs at least as many
    columns as rows: T >= (m+1)(L+n) - 1 (the bound quoted in thesis section 4.2).
    """
    return (m + 1) * (L + state_dim) - 1


@dataclass(frozen=True)
class PEResult:
    """Result of the persistency-of-excitation test (thesis Definition 2)."""

    order: int
    rank: int
    rows: int
    columns: int
    tol: float

    @property
    def is_pe(self) -> bool:
        """True when H_order(u) has full row rank."""
        return self.rank == self.rows

    def describe(self) -> str:
        """One line for logs and error messages."""
        verdict = "persistently exciting" if self.is_pe else "NOT persistently exciting"
        hint = ""
        if self.columns < self.rows:
            hint = f" (only {self.columns} columns for {self.rows} rows: record more data)"
        return f"inputs are {verdict} of order {self.order}: rank {self.rank}/{self.rows}{hint}"


def persistency_of_excitation(
    u_windows: np.ndarray | Sequence[np.ndarray], order: int, rtol: float = 1e-9
) -> PEResult:
    """Rank test of the (mosaic) Hankel matrix H_order(u): PE of that order iff full row rank.

    The numerical rank counts singular values above ``rtol * s_max * max(shape)``, the
    numpy/LAPACK convention, so rounding noise on a constant signal does not count as excitation.
    """
    windows = [u_windows] if isinstance(u_windows, np.ndarray) else list(u_windows)
    H = mosaic_hankel(windows, order)
    rows, cols = H.shape
    s = np.linalg.svd(H, compute_uv=False)
    tol = float(s[0] * max(H.shape) * rtol) if s.size and s[0] > 0 else 0.0
    rank = int(np.sum(s > tol)) if s.size and s[0] > 0 else 0
    return PEResult(order=order, rank=rank, rows=rows, columns=cols, tol=tol)


def hankel_ratio(columns: int, channels: int, L: int) -> float:
    """Width/height ratio of a channel's Hankel matrix (thesis eqs. 5.6 and 5.7).

    For one window of T samples ``columns = T - L + 1``: hr = (T - L + 1) / (channels * L).
    """
    return columns / (channels * L)


def recommend_length(t_ini: int, n: int, p: int, hr_y: float = RECOMMENDED_HR_Y) -> int:
    """Samples T of one window that give the output Hankel ratio hr_y (eq. 5.7 solved for T)."""
    L = t_ini + n
    return int(math.ceil(hr_y * p * L + L - 1))


def _as_windows(x, name: str) -> list[np.ndarray]:
    items = [x] if isinstance(x, np.ndarray) or (len(x) and np.isscalar(x[0])) else list(x)
    out = []
    for k, w in enumerate(items):
        w = np.asarray(w, dtype=float)
        if w.ndim == 1:
            w = w[:, None]
        if w.ndim != 2:
            raise ValueError(f"{name} window {k} must be (T, channels), got shape {w.shape}")
        if not np.all(np.isfinite(w)):
            raise ValueError(f"{name} window {k} contains NaN or inf")
        out.append(w)
    if not out:
        raise ValueError(f"no {name} windows given")
    return out


@dataclass
class HankelData:
    """The DeePC data matrices Up, Yp, Uf, Yf with their metadata (docs/design.md s. 7)."""

    Up: np.ndarray
    Yp: np.ndarray
    Uf: np.ndarray
    Yf: np.ndarray
    t_ini: int
    n: int
    dt: float = 0.05
    input_names: tuple[str, ...] = ()
    output_names: tuple[str, ...] = ()
    window_lengths: tuple[int, ...] = ()
    meta: dict = field(default_factory=dict)
    #: Signals of the windows on the control grid that are not Hankel data (name -> (T, k)
    #: array, windows concatenated), e.g. ``joint_positions`` for the coverage verdict.
    recorded: dict = field(default_factory=dict)

    def __post_init__(self):
        self.t_ini, self.n = int(self.t_ini), int(self.n)
        for name in ("Up", "Yp", "Uf", "Yf"):
            setattr(self, name, np.ascontiguousarray(getattr(self, name), dtype=float))
        c = self.Up.shape[1] if self.Up.ndim == 2 else -1
        if self.t_ini < 1 or self.n < 1:
            raise ValueError(f"t_ini and n must be >= 1, got t_ini={self.t_ini}, n={self.n}")
        m, rem_u = divmod(self.Up.shape[0], self.t_ini)
        p, rem_y = divmod(self.Yp.shape[0], self.t_ini)
        shapes_ok = (
            all(getattr(self, k).ndim == 2 for k in ("Up", "Yp", "Uf", "Yf"))
            and rem_u == 0
            and rem_y == 0
            and m > 0
            and p > 0
            and self.Uf.shape == (self.n * m, c)
            and self.Yp.shape[1] == c
            and self.Yf.shape == (self.n * p, c)
        )
        if not shapes_ok:
            raise ValueError(
                "inconsistent Hankel blocks: "
                f"Up {self.Up.shape}, Yp {self.Yp.shape}, Uf {self.Uf.shape}, Yf {self.Yf.shape} "
                f"for t_ini={self.t_ini}, n={self.n}"
            )
        if not (math.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"dt must be a positive number of seconds, got {self.dt}")
        self.input_names = tuple(self.input_names) or tuple(f"u{i}" for i in range(m))
        self.output_names = tuple(self.output_names) or tuple(f"y{i}" for i in range(p))
        if len(self.input_names) != m or len(self.output_names) != p:
            raise ValueError(
                f"{len(self.input_names)} input names for m={m} and "
                f"{len(self.output_names)} output names for p={p}"
            )
        self.window_lengths = tuple(int(t) for t in self.window_lengths)
        self.recorded = {str(k): np.asarray(v, dtype=float) for k, v in self.recorded.items()}

    # --- construction --------------------------------------------------------------------
    @classmethod
    def from_trajectories(
        cls,
        u,
        y,
        t_ini: int,
        n: int,
        dt: float = 0.05,
        input_names: Sequence[str] = (),
        output_names: Sequence[str] = (),
        meta: dict | None = None,
    ) -> HankelData:
        """Build the data matrices from one window (arrays) or several (lists of arrays).

        u: (T, m) inputs and y: (T, p) outputs, sampled on the control grid dt, oldest first.
        Several windows form a mosaic: each its own Hankel block, columns concatenated.
        """
        uw, yw = _as_windows(u, "input"), _as_windows(y, "output")
        if len(uw) != len(yw):
            raise ValueError(f"{len(uw)} input windows but {len(yw)} output windows")
        L = int(t_ini) + int(n)
        for k, (a, b) in enumerate(zip(uw, yw, strict=True)):
            if a.shape[0] != b.shape[0]:
                raise ValueError(
                    f"window {k}: {a.shape[0]} input samples but {b.shape[0]} output samples"
                )
            if a.shape[0] < L:
                raise ValueError(
                    f"window {k} has {a.shape[0]} samples, fewer than t_ini + n = {L}"
                )
        if len({a.shape[1] for a in uw}) != 1 or len({b.shape[1] for b in yw}) != 1:
            raise ValueError("all windows must have the same input and output channels")
        Hu, Hy = mosaic_hankel(uw, L), mosaic_hankel(yw, L)
        m, p = uw[0].shape[1], yw[0].shape[1]
        k_u, k_y = int(t_ini) * m, int(t_ini) * p
        return cls(
            Up=Hu[:k_u],
            Uf=Hu[k_u:],
            Yp=Hy[:k_y],
            Yf=Hy[k_y:],
            t_ini=t_ini,
            n=n,
            dt=dt,
            input_names=tuple(input_names),
            output_names=tuple(output_names),
            window_lengths=tuple(a.shape[0] for a in uw),
            meta=dict(meta or {}),
        )

    def with_window(self, u, y) -> HankelData:
        """These data plus the Hankel columns of one more window u (T, m), y (T, p): the
        mosaic from_trajectories would build with that window added (online update)."""
        u, y = np.asarray(u, dtype=float), np.asarray(y, dtype=float)
        L = self.t_ini + self.n
        if u.ndim != 2 or y.ndim != 2 or u.shape[1] != self.m or y.shape[1] != self.p:
            raise ValueError(
                f"window must be u (T, {self.m}) and y (T, {self.p}), got {u.shape} and {y.shape}"
            )
        if u.shape[0] != y.shape[0] or u.shape[0] < L:
            raise ValueError(f"window needs as many u as y samples, at least {L}")
        Hu, Hy = block_hankel(u, L), block_hankel(y, L)
        k_u, k_y = self.t_ini * self.m, self.t_ini * self.p
        lengths = self.window_lengths + (u.shape[0],) if self.window_lengths else ()
        return replace(
            self,
            Up=np.hstack([self.Up, Hu[:k_u]]),
            Uf=np.hstack([self.Uf, Hu[k_u:]]),
            Yp=np.hstack([self.Yp, Hy[:k_y]]),
            Yf=np.hstack([self.Yf, Hy[k_y:]]),
            window_lengths=lengths,
            meta=dict(self.meta),
            recorded=dict(self.recorded),
        )

    # --- properties ----------------------------------------------------------------------
    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.Up.shape[0] // self.t_ini

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.Yp.shape[0] // self.t_ini

    @property
    def columns(self) -> int:
        """Number of Hankel columns c (length of DeePC's g)."""
        return self.Up.shape[1]

    @property
    def hr_u(self) -> float:
        """Input Hankel ratio (5.6), from the actual column count (mosaic-aware)."""
        return hankel_ratio(self.columns, self.m, self.t_ini + self.n)

    @property
    def hr_y(self) -> float:
        """Output Hankel ratio (5.7), from the actual column count (mosaic-aware)."""
        return hankel_ratio(self.columns, self.p, self.t_ini + self.n)

    def input_hankel(self) -> np.ndarray:
        """H_{t_ini+n}(u) = [Up; Uf]."""
        return np.vstack([self.Up, self.Uf])

    def pe(self) -> PEResult:
        """Persistency of excitation of order t_ini + n of the stored inputs (rank of [Up; Uf])."""
        H = self.input_hankel()
        s = np.linalg.svd(H, compute_uv=False)
        tol = float(s[0] * max(H.shape) * 1e-9) if s.size and s[0] > 0 else 0.0
        rank = int(np.sum(s > tol)) if s.size and s[0] > 0 else 0
        return PEResult(self.t_ini + self.n, rank, H.shape[0], H.shape[1], tol)

    def summary(self) -> dict:
        """Key facts (for metadata, logs and reports)."""
        pe = self.pe()
        return {
            "t_ini": self.t_ini,
            "n": self.n,
            "dt": self.dt,
            "m": self.m,
            "p": self.p,
            "columns": self.columns,
            "window_lengths": list(self.window_lengths),
            "hr_u": self.hr_u,
            "hr_y": self.hr_y,
            "pe_rank": pe.rank,
            "pe_rows": pe.rows,
            "is_pe": pe.is_pe,
            "recommended_T": recommend_length(self.t_ini, self.n, self.p),
        }

    # --- artifact I/O --------------------------------------------------------------------
    def save(self, path: str | Path) -> Path:
        """Write the artifact (.npz, no pickle) with its metadata as a JSON string."""

        def units(names, rate):
            out = []
            for nm in names:
                try:
                    out.append(unit_of(nm, rate=rate))
                except ValueError:
                    out.append("")
            return out

        meta = dict(self.meta)
        meta.update(
            {
                "format": ARTIFACT_FORMAT,
                "version": ARTIFACT_VERSION,
                "input_names": list(self.input_names),
                "input_units": units(self.input_names, True),
                "output_names": list(self.output_names),
                "output_units": units(self.output_names, False),
                **self.summary(),
            }
        )
        meta.setdefault("created", datetime.now(UTC).isoformat(timespec="seconds"))
        path = Path(path)
        if path.suffix != ".npz":
            raise ValueError(f"artifact path must end in .npz: {path}")
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp.npz")
        np.savez(
            tmp,
            Up=self.Up,
            Yp=self.Yp,
            Uf=self.Uf,
            Yf=self.Yf,
            meta=np.array(json.dumps(meta)),
            **{RECORDED_PREFIX + k: v for k, v in self.recorded.items()},
        )
        tmp.replace(path)  # atomic: a crash never leaves a half-written artifact
        self.meta = meta
        return path

    @classmethod
    def load(cls, path: str | Path) -> HankelData:
        """Read and validate an artifact; ArtifactError with a one-line reason otherwise."""
        path = Path(path)
        if not path.is_file():
            raise ArtifactError(f"Hankel artifact not found: {path}")
        if not zipfile.is_zipfile(path):  # np.load would call any other file "pickled data"
            raise ArtifactError(
                f"{path} is not a Hankel artifact (not an .npz archive; build_hankel writes one)"
            )
        try:
            with np.load(path, allow_pickle=False) as z:
                missing = [k for k in ("Up", "Yp", "Uf", "Yf", "meta") if k not in z.files]
                if missing:
                    raise ArtifactError(
                        f"{path} is not a deepc_ros Hankel artifact (missing {', '.join(missing)})"
                    )
                arrays = {k: np.array(z[k]) for k in ("Up", "Yp", "Uf", "Yf")}
                recorded = {
                    k[len(RECORDED_PREFIX) :]: np.array(z[k])
                    for k in z.files
                    if k.startswith(RECORDED_PREFIX)
                }
                meta_raw = str(z["meta"][()])
        except ArtifactError:
            raise
        except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as exc:
            raise ArtifactError(f"cannot read Hankel artifact {path}: {exc}") from None
        try:
            meta = json.loads(meta_raw)
        except json.JSONDecodeError as exc:
            raise ArtifactError(f"{path}: metadata is not valid JSON ({exc})") from None
        if not isinstance(meta, dict) or meta.get("format") != ARTIFACT_FORMAT:
            raise ArtifactError(f"{path} is not a deepc_ros Hankel artifact (format field)")
        if meta.get("version") != ARTIFACT_VERSION:
            raise ArtifactError(
                f"{path}: artifact version {meta.get('version')} is not supported "
                f"(this deepc_ros reads version {ARTIFACT_VERSION}); rebuild it with build_hankel"
            )
        for k, a in {**arrays, **recorded}.items():
            if a.ndim != 2 or not np.all(np.isfinite(a)):
                raise ArtifactError(f"{path}: matrix {k} is not a finite 2-D array")
        try:
            return cls(
                **arrays,
                t_ini=int(meta["t_ini"]),
                n=int(meta["n"]),
                dt=float(meta["dt"]),
                input_names=tuple(meta["input_names"]),
                output_names=tuple(meta["output_names"]),
                window_lengths=tuple(meta.get("window_lengths", ())),
                meta=meta,
                recorded=recorded,
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ArtifactError(f"{path}: inconsistent artifact ({exc})") from None
