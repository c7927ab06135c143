"""``--workers N`` / ``--cluster ADDRESS``: the same two flags for every command that matches."""
from __future__ import annotations

from contextlib import contextmanager

from ._options import positive_int


def add_cluster_args(p) -> None:
    g = p.add_argument_group("matching on several processes or machines (Dask; pip install \"fmrt-sfm[distributed]\")")
    g.add_argument("--workers", type=positive_int, metavar="N",
                   help="match on a local cluster of N worker processes (one thread each)")
    g.add_argument("--cluster", metavar="ADDRESS",
                   help="match on a running Dask scheduler, e.g. tcp://host:8786 (`dask scheduler`, `dask worker`, "
                        "or dask-jobqueue on SLURM/PBS); the images must be readable at the same path on the workers")


@contextmanager
def cluster_client(args):
    """A client for the command's flags (None without them), closed at the end."""
    if not getattr(args, "workers", None) and not getattr(args, "cluster", None):
        yield None
        return
    from ..errors import UserError

    if args.workers and args.cluster:
        raise UserError("--workers and --cluster exclude each other")
    from ..cluster import check_cluster_address, make_client

    if args.cluster:
        check_cluster_address(args.cluster)

    client = make_client(args.workers, args.cluster)
    try:
        yield client
    finally:
        cluster = getattr(client, "cluster", None)
        client.close()
        if cluster is not None and args.workers:
            cluster.close()
