"""The encbilat lab server: FastAPI app, storage, auth, trial supervisor.

Layers (FastAPI full-stack template): :mod:`server.settings` (typed settings),
:mod:`server.storage` (SQLite engine: one writer thread, reader connections),
:mod:`server.crud` (queries), :mod:`server.auth` (tokens, sessions, roles),
:mod:`server.deps` (FastAPI dependencies), :mod:`server.routes` (one module per
resource), :mod:`server.supervisor` (trial queue, worker processes, the
:class:`~server.realtime.RealtimeBackend` seam), :mod:`server.app` (``create_app``).

Nothing here builds an app or opens a database at import time.
"""

__all__: list[str] = []
