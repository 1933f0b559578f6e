"""Sweeps on a Dask cluster: the optional extra ``distributed`` (requirements-extra.txt), never the core.

    with connect("tcp://host:8786") as (executor, stop):       # a running `dask scheduler`
        run_many(configs, executor=executor, stop=stop)
    with connect("local", workers=2) as (executor, stop): ...   # a LocalCluster on this machine

``executor`` is the client's ``concurrent.futures`` view (``Client.get_executor``),
``stop`` a ``distributed.Event`` that running runs poll (tooling.runs.Polled), so a
sweep on a cluster saves, stops and resumes as a local one does (README, "Sweeps
on a cluster").  A worker that dies takes its run with it: Dask runs it again on
another worker up to ``distributed.scheduler.allowed-failures`` times (Dask's
default 3), then the run fails with one line (``KilledWorker: ...``).
"""

import contextlib
import signal
import uuid


def distributed():
    """The ``distributed`` module; ValueError saying how to install it if it is not."""
    try:
        import distributed as dd
    except ImportError:
        raise ValueError("--dask needs Dask's distributed, an optional extra: "
                         "pip install -r requirements-extra.txt") from None
    return dd


@contextlib.contextmanager
def connect(address, workers=1):
    """(executor, stop) for the scheduler at ``address``, or for a LocalCluster of ``workers`` single-threaded
    worker processes if ``address`` is "local"; closed (and the LocalCluster stopped) when the block ends.
    ValueError, naming the address, if no scheduler answers there within 10 s."""
    dd = distributed()
    with contextlib.ExitStack() as stack:
        if address == "local":
            # The workers are started ignoring SIGINT, which stays so across exec: a terminal's Ctrl-C reaches
            # the whole process group, and the sweep stops its runs itself (``stop``), keeping what they did.
            previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
            try:
                target = stack.enter_context(dd.LocalCluster(
                    n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None))
            finally:
                signal.signal(signal.SIGINT, previous)
        else:
            target = address
        try:
            client = stack.enter_context(dd.Client(target, timeout="10s", set_as_default=False))
        except (OSError, TimeoutError, ValueError) as err:
            raise ValueError(f"--dask {address}: no Dask scheduler answered there ({type(err).__name__}: "
                             f"{' '.join(str(err).split())[:160]})") from None
        stop = dd.Event(f"maxher-stop-{uuid.uuid4().hex}", client=client)
        yield client.get_executor(), stop
