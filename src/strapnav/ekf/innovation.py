"""The uniform innovation record every aiding update yields, and a columnar log of them."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .state import KIND_NAMES, NX


@dataclass(frozen=True)
class Innovation:
    """One aiding update: measurement ``z``, prediction ``z_pred``, Jacobian ``H``
    (m x NX, error state), noise ``R``, innovation covariance ``S``, normalised
    innovation squared ``nis`` (chi-square with ``dof`` degrees of freedom when the filter
    is consistent) and whether the gate ``accepted`` it."""

    source: str
    t_us: int
    z: np.ndarray
    z_pred: np.ndarray
    H: np.ndarray
    R: np.ndarray
    S: np.ndarray
    nis: float
    accepted: bool

    @property
    def dof(self) -> int:
        return int(self.z.shape[0])

    @property
    def y(self) -> np.ndarray:
        return self.z - self.z_pred


@dataclass
class InnovationLog:
    """Columnar innovation records (``used`` False: the event was decimated or disabled)."""

    t_us: np.ndarray
    kind: np.ndarray
    used: np.ndarray
    accepted: np.ndarray
    nis: np.ndarray
    dof: np.ndarray
    z: np.ndarray  # (n, 3), first dof entries valid
    z_pred: np.ndarray
    H: np.ndarray  # (n, 3, 15)
    R: np.ndarray  # (n, 3, 3)
    S: np.ndarray  # (n, 3, 3)

    @classmethod
    def empty(cls, n: int) -> InnovationLog:
        return cls(
            t_us=np.zeros(n, dtype=np.int64), kind=np.zeros(n, dtype=np.int64),
            used=np.zeros(n, dtype=np.bool_), accepted=np.zeros(n, dtype=np.bool_),
            nis=np.full(n, np.nan), dof=np.zeros(n, dtype=np.int64),
            z=np.zeros((n, 3)), z_pred=np.zeros((n, 3)), H=np.zeros((n, 3, NX)),
            R=np.zeros((n, 3, 3)), S=np.zeros((n, 3, 3)),
        )

    @classmethod
    def from_records(cls, kinds: list[int], recs: list[Innovation | None], t_us: list[int]) -> InnovationLog:
        log = cls.empty(len(recs))
        for i, (k, r, t) in enumerate(zip(kinds, recs, t_us, strict=True)):
            log.kind[i] = k
            log.t_us[i] = t
            if r is None:
                continue
            m = r.dof
            log.used[i] = True
            log.accepted[i] = r.accepted
            log.nis[i] = r.nis
            log.dof[i] = m
            log.z[i, :m] = r.z
            log.z_pred[i, :m] = r.z_pred
            log.H[i, :m] = r.H
            log.R[i, :m, :m] = r.R
            log.S[i, :m, :m] = r.S
        return log

    def __len__(self) -> int:
        return int(self.t_us.shape[0])

    def __getitem__(self, source: str):  # noqa: ANN204 - one source as a DataFrame (strapnav.api)
        from ..api import innovation_frame
        return innovation_frame(self, source, getattr(self, "params", None))

    def sources(self) -> list[str]:
        """The aiding sources with at least one evaluated update (keys for ``[source]``)."""
        return [name for k, name in enumerate(KIND_NAMES) if (self.used & (self.kind == k)).any()]

    def __iter__(self):  # noqa: ANN204 - mapping-like: the sources, not the records
        return iter(self.sources())

    def __contains__(self, source: object) -> bool:
        return source in self.sources()

    def to_pandas(self) -> dict:  # {source: DataFrame} (strapnav.api)
        from ..api import innovation_frames
        return innovation_frames(self, getattr(self, "params", None))

    def record(self, i: int) -> Innovation:
        m = int(self.dof[i])
        return Innovation(
            source=KIND_NAMES[int(self.kind[i])], t_us=int(self.t_us[i]), z=self.z[i, :m].copy(),
            z_pred=self.z_pred[i, :m].copy(), H=self.H[i, :m].copy(), R=self.R[i, :m, :m].copy(),
            S=self.S[i, :m, :m].copy(), nis=float(self.nis[i]), accepted=bool(self.accepted[i]),
        )

    def summary(self) -> dict[str, dict[str, float]]:
        """Per source: updates used, accepted, rejected, mean NIS / dof of accepted ones."""
        out: dict[str, dict[str, float]] = {}
        for k, name in enumerate(KIND_NAMES):
            sel = self.used & (self.kind == k)
            if not sel.any():
                continue
            acc = sel & self.accepted
            mean_nis = float(np.mean(self.nis[acc])) if acc.any() else float("nan")
            dof = float(np.mean(self.dof[acc])) if acc.any() else float("nan")
            out[name] = {
                "used": int(sel.sum()), "accepted": int(acc.sum()),
                "rejected": int(sel.sum() - acc.sum()), "mean_nis": mean_nis, "dof": dof,
            }
        return out
