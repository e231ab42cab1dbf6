"""See the change in 3D: an interactive web viewer (viser) and change fly-through videos.

* :func:`view` serves a run folder in the browser (``splatkit view RUN``).
* :mod:`splatkit.viewer.paths` makes camera paths (orbit, spiral, interpolation, path files).
* :mod:`splatkit.viewer.video` renders RGB | change overlay | mask frames along a path to MP4 / PNG.

viser is imported only when a viewer starts, so paths and videos work without it.
"""

from __future__ import annotations

import time
from typing import TYPE_CHECKING

from splatkit.viewer.run import ViewerRun, load_run

if TYPE_CHECKING:
    from splatkit.viewer.server import ChangeViewer


def view(run_or_result, port: int = 8080, block: bool = True, *, host: str = "127.0.0.1") -> ChangeViewer:
    """Serve a finished run in the browser.

    Parameters
    ----------
    run_or_result : path, detect result or notebook Run
        A run folder written by ``splatkit detect`` / ``splatkit demo``, the result of
        :func:`splatkit.detect`, or a :class:`splatkit.notebook.Run` (see :func:`load_run`).
    port : int
        Port to listen on (the next free one when it is taken; the URL printed says which).
    block : bool
        Serve until Ctrl-C (True, the command line), or return the running viewer at once (False,
        notebooks and tests; call ``.stop()`` on it when done).
    host : str
        Interface to bind; the default keeps the viewer private to this machine. ``0.0.0.0``
        shares it with the network.

    Returns
    -------
    ChangeViewer
        The viewer (already stopped when ``block`` returned after Ctrl-C).
    """
    from splatkit.viewer.server import ChangeViewer

    start = time.perf_counter()
    viewer = ChangeViewer(load_run(run_or_result), host=host, port=port)
    print(f"splatkit viewer: {viewer.url} (started in {time.perf_counter() - start:.1f} s)", flush=True)
    if block:
        try:
            while True:
                time.sleep(3600)
        except KeyboardInterrupt:
            viewer.stop()
    return viewer


__all__ = ["ViewerRun", "load_run", "view"]
