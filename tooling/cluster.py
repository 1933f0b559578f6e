"""Sweeps on a Dask cluster: the optional extra ``distributed`` (requirements-extra.txt), never the core.

    with connect("tcp://host:8786") as (executor, stop):       # a running `dask scheduler`
        run_many(configs, executor=executor, stop=stop)
    with connect("local", workers=2) as (executor, stop): ...   # a LocalCluster on this machine

``executor`` is the client's ``concurrent.futures`` view (``Client.get_executor``),
``stop`` a ``distributed.Event`` that running runs poll (tooling.runs.Polled), so a
sweep on a cluster saves, stops and resumes as a local one does (README, "Sweeps
on a cluster"); ``stop.workers()`` counts the scheduler's workers.  An address is
checked before it is used: its form before any name lookup (parse_address), then
that a Dask scheduler answers there within 10 s (probe_scheduler).  A worker that dies takes its run with it: Dask runs it again on
another worker up to ``distributed.scheduler.allowed-failures`` times (Dask's
default 3), then the run fails with one line (``KilledWorker: ...``).
"""

import contextlib
import functools
import os
import re
import socket
import struct
import threading
import uuid

ASK_WAIT = 2.0  # seconds any other call to the scheduler may take (a frozen one never answers; runs.py gives up)
HANDSHAKE_WAIT = 10.0  # seconds a scheduler has to open its handshake (the documented limit of --dask ADDRESS)
ADDRESS = re.compile(r"(?:tcp://)?(?P<host>\[[0-9a-fA-F:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252}[A-Za-z0-9])?):"
                     r"(?P<port>[0-9]{1,5})")


# Without a dashboard a scheduler still serves its health and metrics routes over HTTP, on port 8787 unless told
# otherwise (a second cluster then warns "Port 8787 is already in use"): on loopback, on a port of the system's choice.
LOOPBACK_HTTP = {"dashboard_address": "127.0.0.1:0"}
# A worker preload's text (distributed.preloading runs it in each worker process as it starts): a terminal's Ctrl-C
# reaches the whole process group, and the sweep stops its runs itself (``stop``), keeping what they did.
IGNORE_SIGINT = "import signal\nsignal.signal(signal.SIGINT, signal.SIG_IGN)\n"


def distributed():
    """The ``distributed`` module; ValueError saying how to install it if it is not."""
    try:
        import distributed as dd
    except ImportError:
        raise ValueError("--dask needs Dask's distributed, an optional extra: "
                         "pip install -r requirements-extra.txt") from None
    return dd


def parse_address(address):
    """(host, port) of a scheduler address, tcp://HOST:PORT or HOST:PORT; ValueError for anything else, before
    any name lookup or connection."""
    m = ADDRESS.fullmatch(address or "")
    if not m or not 0 < int(m["port"]) < 65536:
        raise ValueError(f"--dask {address!r} is not a scheduler address: give tcp://HOST:PORT (a `dask scheduler` "
                         "prints it) or 'local'")
    return m["host"].strip("[]"), int(m["port"])


def probe_scheduler(address, wait=HANDSHAKE_WAIT):
    """ValueError, naming the address, unless a Dask scheduler listens there: a scheduler speaks first, a frame
    whose first 8 bytes are its small length (distributed/comm/tcp.py); an HTTP server or a silent peer does not."""
    host, port = parse_address(address)
    try:
        with socket.create_connection((host, port), timeout=wait) as conn:
            conn.settimeout(wait)
            head = b""
            while len(head) < 8:
                chunk = conn.recv(8 - len(head))
                if not chunk:
                    raise ValueError(f"--dask {address}: the peer closed the connection without a Dask handshake")
                head += chunk
    except socket.timeout:
        raise ValueError(f"--dask {address}: something answers there, but no Dask scheduler: it sent no handshake "
                         f"within {wait:g} s") from None
    except OSError as err:
        raise ValueError(f"--dask {address}: no Dask scheduler answered there ({err.strerror or err})") from None
    if not 0 < struct.unpack("<Q", head)[0] < 2 ** 24:
        raise ValueError(f"--dask {address}: something answers there, but not a Dask scheduler (it sent "
                         f"{head!r})")


@contextlib.contextmanager
def quiet_dask():
    """Within the block, Dask's own log lines (tracebacks of a lost scheduler, "Failed to reconnect") are not
    printed: the sweep reports what happened to each run in one line of its own."""
    import logging

    names = ["distributed", *(n for n in logging.root.manager.loggerDict if n.startswith("distributed."))]
    levels = {name: logging.getLogger(name).level for name in names}
    for name in names:
        logging.getLogger(name).setLevel(logging.CRITICAL + 1)
    try:
        yield
    finally:
        for name, level in levels.items():
            logging.getLogger(name).setLevel(level)


def bounded(call, wait=ASK_WAIT):
    """``call()`` on a thread of its own, waited for at most ``wait`` seconds: True if it returned in time.  Its
    errors are dropped: a scheduler that does not answer is found by the next question (runs._workers)."""
    def quietly():
        with contextlib.suppress(Exception):
            call()

    thread = threading.Thread(target=quietly, daemon=True)
    thread.start()
    thread.join(wait)
    return not thread.is_alive()


@contextlib.contextmanager
def quietly_started(make):
    """``make()``'s cluster, its worker processes started with /dev/null as their stderr: a stop signal that reaches
    a worker before its preload (IGNORE_SIGINT) has run ends it, and its KeyboardInterrupt traceback is not this
    command's to print.  This process never ignores a stop: the caller sees the signal, and then the failed start."""
    saved = os.dup(2)
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 2)
        try:
            made = make()
        finally:
            os.dup2(saved, 2)
    finally:
        os.close(saved)
    with made:
        yield made


@contextlib.contextmanager
def connect(address, workers=1):
    """(executor, stop) for the scheduler at ``address``, or for a LocalCluster of ``workers`` single-threaded
    worker processes if ``address`` is "local"; closed (and the LocalCluster stopped) when the block ends.
    ValueError, naming the address, if no scheduler answers there within 10 s."""
    dd = distributed()
    with contextlib.ExitStack() as stack:
        stack.enter_context(quiet_dask())
        if address == "local":
            target = stack.enter_context(quietly_started(lambda: dd.LocalCluster(
                n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                scheduler_kwargs=LOOPBACK_HTTP, preload=[IGNORE_SIGINT])))
        else:
            probe_scheduler(address)  # first: Dask itself would hang on a silent peer, or read HTTP as a length
            target = address
        try:
            client = dd.Client(target, timeout="10s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as err:
            raise ValueError(f"--dask {address}: no Dask scheduler answered there ({type(err).__name__}: "
                             f"{' '.join(str(err).split())[:160]})") from None
        stack.callback(bounded, lambda: client.close(timeout=ASK_WAIT))  # closed, even by a frozen scheduler
        stop = dd.Event(f"maxher-stop-{uuid.uuid4().hex}", client=client)
        stop.set = functools.partial(bounded, stop.set)  # here only: a worker's copy is the plain Event (its name)
        stop.workers = lambda: len(client.nthreads(callback_timeout=ASK_WAIT))  # the scheduler's workers (run_many)
        yield client.get_executor(), stop
