"""``splatkit view RUN``: serve a finished run in the browser (viser)."""

from __future__ import annotations

import argparse

EPILOG = """examples:
  splatkit view runs/demo                      then open http://127.0.0.1:8080
  splatkit view runs/demo --port 8090
  splatkit view runs/demo --host 0.0.0.0       share with the network (anyone who can reach the port sees it)
"""


def handler(args: argparse.Namespace) -> int:
    from splatkit.viewer import view

    view(args.run, port=args.port, block=True, host=args.host)
    return 0


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "view", help="interactive 3D viewer of a run: change splats, instances, cameras (viser, in the browser)",
        description="Serve the change-aware model of RUN (a folder written by `splatkit detect`) as Gaussian "
                    "splats with the change heat-map, the 3D change instances, the captured cameras with their "
                    "photos (click one for its change mask) and 3DGS_ref. Reads only the run folder; Ctrl-C stops.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", help="run folder (holds change_3dgs.ply and metrics.json)")
    p.add_argument("--port", type=int, default=8080, help="port (default 8080; the next free one when taken)")
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1, this machine only; 0.0.0.0 for the network)")
    p.set_defaults(func=handler)
