"""``siloquake analyze --engine dask``: tasks on an existing ``dask.distributed`` cluster.

:class:`DaskEngine` maps one picklable, module-level function over a list of tasks on a
scheduler (a user's HPC through dask-jobqueue, a Kubernetes deployment, a ``LocalCluster``):
one Dask task per item, retried when it raises, re-run elsewhere when its worker is lost (Dask's
own bookkeeping), each result handed to a callback as it arrives and returned in task order
whatever the order of arrival, so the caller's numbers do not depend on the cluster. It knows
nothing of what the tasks compute. ``dask.distributed`` is imported only when an engine is built.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

from drivers.errors import SiloquakeError


class EngineError(SiloquakeError, RuntimeError):
    """The engine cannot run (no scheduler at the address, dask not installed, a task that
    failed on every retry); the message says which."""


class DaskEngine:
    """Tasks on the ``dask.distributed`` scheduler at ``address`` (e.g. ``tcp://10.0.0.5:8786``),
    or on an already connected ``client``. The workers must be able to import siloquake (the
    same version) and to read the task inputs (recordings by absolute path on a file system
    they share: ``docs/analyze.md``). ``retries``: extra attempts of a task that raises."""

    name = "dask"

    def __init__(
        self,
        address: str | None = None,
        *,
        client: Any = None,
        retries: int = 2,
        timeout_s: float = 30.0,
    ) -> None:
        try:
            from dask.distributed import Client
        except ImportError:
            raise EngineError(
                "the dask engine needs dask.distributed: pip install 'siloquake[cluster]'"
            ) from None
        self._own = client is None
        if client is None:
            if not address:
                raise EngineError("the dask engine needs a scheduler address (--scheduler)")
            try:
                client = Client(address, timeout=f"{timeout_s}s", set_as_default=False)
            except (OSError, TimeoutError) as exc:
                raise EngineError(f"cannot reach the Dask scheduler at {address}: {exc}") from None
        self.client = client
        self.retries = int(retries)

    def map(
        self,
        fn: Callable[[Any], Any],
        tasks: Sequence[Any],
        on_done: Callable[[int, Any], None] | None = None,
    ) -> list[Any]:
        from dask.distributed import as_completed

        # pure=False: every task runs even when two have equal arguments; the key carries the
        # task's index so results find their slot
        futures = [
            self.client.submit(
                fn, t, key=f"siloquake-{i}-{id(tasks)}", pure=False, retries=self.retries
            )  # fmt: skip
            for i, t in enumerate(tasks)
        ]
        index = {f.key: i for i, f in enumerate(futures)}
        out: list[Any] = [None] * len(tasks)
        try:
            for fut in as_completed(futures, loop=self.client.loop):
                i = index[fut.key]
                try:
                    out[i] = fut.result()
                except Exception as exc:  # noqa: BLE001 - any task error ends the run clearly
                    raise EngineError(
                        f"task {i} failed after {self.retries + 1} attempt(s): "
                        f"{type(exc).__name__}: {exc}"
                    ) from None
                if on_done is not None:
                    on_done(i, out[i])
        finally:
            for f in futures:
                f.release()
        return out

    def close(self) -> None:
        if self._own:
            self.client.close()
