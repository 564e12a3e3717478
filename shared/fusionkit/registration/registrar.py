"""The registrar's core: every sensor's transform to the main sensor, from skeletons over time.

Per frame (paper, "Extrinsic Registration"): for each pair of sensors that see the same user at
the same instant, the relative-skeleton filter keeps the joints both agree on and adds their
absolute positions, weighted by the inverse of their predicted error variance, to the pair's
point cloud. Every ``solve_interval_s`` each pair's cloud is solved (a simplified ICP with
known correspondences) and every sensor's transform to the main sensor is composed along the
best path of solved pairs (chaining, so a sensor that shares no space with the main sensor is
registered through its neighbours).

No I/O and no clock: callers pass mesh times; the service and the offline evaluator drive the
same object. :class:`Registrar` is the façade over the parts, one module each:

- :mod:`.state` — settings, statuses and the state the parts share;
- :mod:`.sampling` — frames to pair clouds (matching, the filter, mirrored and stale pairs);
- :mod:`.solving` — the periodic solve (snapshot, pure computation, apply), on the one
  :class:`~.schedule.SolveSchedule` the registrar owns;
- :mod:`.graph` — chaining along the cheapest path, joint refinement;
- :mod:`.status` — what a registration says and when it changed;
- :mod:`.commands` and :mod:`.persistence` — reset/set/main/freeze/unfreeze; snapshot/restore.
"""

from __future__ import annotations

import numpy as np

from fusionkit.frames import BodyFrame, body_arrays
from fusionkit.geometry import RigidTransform
from fusionkit.registration import commands, persistence, sampling, solving
from fusionkit.registration.solve import PairSolution
from fusionkit.registration.solving import SolveJob, SolveResult
from fusionkit.registration.state import (
    DEPTH_BIAS_MODES,
    MARKER_JOINT,
    POOR_DIVERSITY_NOTE,
    STALE_NOTE,
    STATUSES,
    USER_MODES,
    CommandError,
    PairStats,
    RegistrarSettings,
    RegistrarState,
    SensorRegistration,
)
from fusionkit.registration.status import see

# The vocabulary (declared once, in .state) and the facade.
__all__ = ["Registrar", "RegistrarSettings", "SensorRegistration", "PairStats", "CommandError"]
__all__ += ["STATUSES", "USER_MODES", "DEPTH_BIAS_MODES", "MARKER_JOINT"]
__all__ += ["POOR_DIVERSITY_NOTE", "STALE_NOTE", "SolveJob", "SolveResult"]


class Registrar(RegistrarState):
    """Skeleton-based extrinsic registration of a set of sensors (see the module doc)."""

    def __init__(self, settings: RegistrarSettings | None = None):
        super().__init__(settings)
        if self.main_sensor is not None:
            see(self, self.main_sensor)

    @property
    def _pairs(self):  # the registration benchmark reads the pairs under this name
        return self.pairs

    def pair_stats(self, s: str, o: str) -> PairStats:
        return self.pair(s, o)[0].stats

    def pair_solution(self, s: str, o: str) -> PairSolution | None:
        """The latest solution of a pair, mapping the larger id's camera to the smaller's."""
        return self.pair(s, o)[0].solution

    # -- input ------------------------------------------------------------------------------

    def add_frame(
        self,
        sensor: str,
        t_ns: int,
        ids: np.ndarray,
        positions: np.ndarray,
        states: np.ndarray,
        errors_cm: np.ndarray,
    ) -> None:
        """One rated body frame: ids (B,), positions (B, 25, 3) m camera frame, states (B, 25),
        errors_cm (B, 25) predicted errors; t_ns its capture time on the mesh clock."""
        obs = sampling.skeleton_observation(t_ns, ids, positions, states, errors_cm)
        see(self, sensor)
        self.frames += 1
        self.schedule.frame(obs.t_ns)
        sampling.ingest(self, sensor, obs, self.history, sampling.compare_skeletons)

    def add_body_frame(
        self, frame: BodyFrame, errors_cm: np.ndarray, t_ns: int | None = None
    ) -> None:
        """A rated frame; ``t_ns`` its mesh capture time (default ``frame.t_capture_ns``)."""
        t = frame.t_capture_ns if t_ns is None else t_ns
        ids, positions, states, _ = body_arrays(frame)
        self.add_frame(frame.sensor_id, t, ids, positions, states, errors_cm)

    def add_markers(self, sensor: str, t_ns: int, positions: np.ndarray) -> None:
        """One marker frame: positions (M, 3) m camera frame. Only a frame with exactly one
        marker is used (correspondence of several markers needs a registration)."""
        obs = sampling.marker_observation(t_ns, positions, self.settings.marker_error_cm)
        see(self, sensor)
        self.schedule.frame(obs.t_ns)
        sampling.ingest(self, sensor, obs, self.marker_history, sampling.compare_markers)

    # -- the periodic solve -----------------------------------------------------------------

    def solve_due(self, now_ns: int) -> bool:
        """Whether the solve schedule says to solve at ``now_ns`` (mesh ns)."""
        return self.schedule.due(now_ns)

    def solve_if_due(self, now_ns: int) -> list[str] | None:
        """Solve when the schedule says so: the sensors whose registration changed, or None
        when no solve was due."""
        return self.solve(now_ns) if self.schedule.due(now_ns) else None

    def solve(self, t_ns: int) -> list[str]:
        """Solve every pair with enough samples, recompose every sensor's registration, and
        return the sensors whose published registration changed."""
        return self.finish_solve(self.begin_solve(t_ns).compute())

    def begin_solve(self, t_ns: int) -> SolveJob:
        """The first step of a solve at ``t_ns``: a snapshot of the clouds (the schedule counts
        the solve as done at ``t_ns``). Its ``compute()`` is pure and may run on any thread;
        give the result to :meth:`finish_solve`."""
        self.schedule.solved(t_ns)
        return solving.snapshot(self, t_ns)

    def finish_solve(self, result: SolveResult) -> list[str]:
        """Apply a solve's result; the sensors whose published registration changed. A solve
        that changed nothing with every sensor registered lets the schedule back off."""
        changed = solving.apply(self, result)
        settled = not changed and all(r.status == "registered" for r in self.current.values())
        self.schedule.settle(settled)
        return changed

    # -- output -----------------------------------------------------------------------------

    def registration(self, sensor: str) -> SensorRegistration:
        """The current registration of ``sensor`` (KeyError if never heard of)."""
        return self.current[sensor]

    def registrations(self) -> dict[str, SensorRegistration]:
        return dict(sorted(self.current.items()))

    # -- commands ---------------------------------------------------------------------------

    def reset(self, sensor: str | None, t_ns: int) -> list[str]:
        """Forget the registration of ``sensor`` (None: of every sensor) and its clouds."""
        self.schedule.restart()
        return commands.reset(self, sensor, t_ns)

    def set_transform(self, sensor: str, transform: RigidTransform, t_ns: int) -> list[str]:
        """Set ``sensor``'s transform to the main sensor by hand; it is frozen until unfrozen."""
        self.schedule.restart()
        return commands.set_transform(self, sensor, transform, t_ns)

    def freeze(self, sensor: str | None, t_ns: int) -> list[str]:
        """Stop refining ``sensor`` (None: every sensor): its transform stays as it is."""
        self.schedule.restart()
        return commands.freeze(self, sensor, t_ns)

    def unfreeze(self, sensor: str | None, t_ns: int) -> list[str]:
        """Let the registrar refine ``sensor`` (None: every sensor) again."""
        self.schedule.restart()
        return commands.unfreeze(self, sensor, t_ns)

    def set_main(self, sensor: str, t_ns: int) -> list[str]:
        """Make ``sensor`` the main sensor; fixed transforms are re-expressed in its frame."""
        self.schedule.restart()
        return commands.set_main(self, sensor, t_ns)

    # -- persistence ------------------------------------------------------------------------

    def snapshot(self) -> dict:
        """JSON-able state worth keeping across a restart (transforms, not clouds)."""
        return persistence.snapshot(self)

    def restore(self, snap: dict, t_ns: int) -> list[str]:
        """Resume from a :meth:`snapshot`; ValueError naming the field if it is malformed."""
        return persistence.restore(self, snap, t_ns)
