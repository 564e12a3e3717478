"""The registration's words that messages and the core share: the statuses of a sensor's
registration and the registrar's user modes. A module of its own, importing nothing, so the
wire messages (:mod:`fusionkit.mesh.messages.registration`) check them without importing the
registrar core (and scipy with it: a fifth of a capture process's start)."""

__all__ = ["STATUSES", "USER_MODES"]

#: What a sensor's registration is (see :mod:`fusionkit.registration.status`).
STATUSES = ("unregistered", "converging", "registered", "stale")
#: How the registrar matches the skeletons of an unregistered pair (RegistrarSettings).
USER_MODES = ("auto", "single", "pose")
