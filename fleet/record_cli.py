"""``cellfleet record FILE.mcap`` and ``cellfleet plot FILE.mcap --out DIR``.

``record`` joins the bus (a peer connecting to ``--connect``, default the local router on
``tcp/127.0.0.1:7447``), subscribes to everything under ``cellfleet/<site>/**`` and writes
it to MCAP, one channel per key (fleet/recording.py): camera frames as
``foxglove.CompressedImage``, JSON messages under their msgspec JSON schema. A progress line
on stderr shows messages and bytes per key about once a second. It stops after
``--duration`` S, on Ctrl-C (SIGINT) or SIGTERM; the file is finished (summary, index) in
every case. With ``--keys`` (or ``$CELLFLEET_KEYS``) only the samples a component would act
on are recorded: on the sealed kinds, a seal the site's public keys verify, fresh and not
replayed (the others are counted on the progress line); the kinds nobody seals (mission
submissions, stop-alls) as they come. Without keys everything is recorded, unverified.
``plot`` rebuilds the robots' time series from a recording and writes the figures of
``cellfleet sim run`` (paths with references, tracking error, velocities, Ĵv/Ĵω).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import queue
import signal
import sys
import threading
import time
from pathlib import Path

RECV_QUEUE = 100_000  # samples between the zenoh threads and the writer; beyond: dropped


def register(sub: argparse._SubParsersAction) -> None:
    from fleet.session import add_zenoh_args

    rec = sub.add_parser(
        "record", help="record the site's bus to an MCAP file", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    rec.add_argument("file", metavar="FILE.mcap", help="output file (overwritten)")
    rec.add_argument("--duration", type=float, default=None, metavar="S",
                     help="stop after S seconds (default: until Ctrl-C)")  # fmt: skip
    rec.add_argument("--quiet", action="store_true", help="no progress line")
    add_zenoh_args(rec, keys=True)
    rec.set_defaults(func=_record)

    plot = sub.add_parser(
        "plot", help="figures of an MCAP recording", description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    plot.add_argument("file", metavar="FILE.mcap", help="a recording of `cellfleet record`")
    plot.add_argument("--out", required=True, metavar="DIR", help="folder for the PNGs")
    plot.set_defaults(func=_plot)


class BusRecorder:
    """Subscribes to ``P/**`` on ``session`` and hands the samples to an McapSink.

    The zenoh callback only queues; :meth:`drain` (the caller's thread) writes. Use as a
    context manager, or call :meth:`close`: it undeclares, writes what is queued and
    finishes the file. ``trust`` (a ``fleet.bus.Trust`` with the site's keys): only the
    samples and latched values it believes are recorded, the others counted in its
    ``refused``."""

    def __init__(self, session, site: str, path: str | Path, trust=None) -> None:
        from fleet.recording import McapSink

        self.path = Path(path)
        self._file = self.path.open("wb")
        self.sink = McapSink(self._file, site, profile="cellfleet")
        self.dropped = 0
        self.trust = trust
        self._q: queue.Queue = queue.Queue(RECV_QUEUE)
        self._lock = threading.Lock()
        self.t_start = time.monotonic()
        on_sample = self._on_sample
        if trust is not None:
            from fleet.bus import screened

            on_sample = screened(trust, bytes, self._on_item)
        self._sub = session.declare_subscriber(f"{self.sink.keys.prefix}/**", on_sample)
        self._fetch_latched(session, site)

    @property
    def refused(self) -> int:
        """Samples and latched values not recorded: ``trust`` did not believe them."""
        return 0 if self.trust is None else sum(self.trust.refused.values())

    def _fetch_latched(self, session, site: str) -> None:
        """A recorder that joins late still records the present: the latched values
        (obstacles, camera info, assignments, mission states…) published before it came
        are asked for once, with a ``get`` per latched kind."""
        import zenoh

        from common.keys import SERVICES
        from fleet.acl import key_expr

        vouched = None
        if self.trust is not None:  # a latched value: its answer's seal must be right
            from fleet.bus import screened

            vouched = screened(self.trust, bytes, self._on_item, fetched=True)

        def on_reply(reply) -> None:
            ok = reply.ok
            if ok is None:
                return
            if vouched is not None:
                vouched(ok)
                return
            att = ok.attachment
            self._put((str(ok.key_expr), ok.payload.to_bytes(),
                       None if att is None else att.to_bytes(), time.time()))  # fmt: skip

        for kind, spec in SERVICES.items():
            if spec.latched:
                session.get(key_expr(kind, site), zenoh.handlers.Callback(on_reply),
                            timeout=2.0)  # fmt: skip

    def _put(self, item) -> None:
        try:
            self._q.put_nowait(item)
        except queue.Full:
            self.dropped += 1

    def _on_sample(self, sample) -> None:
        import zenoh

        if sample.kind == zenoh.SampleKind.DELETE:
            return
        att = sample.attachment
        self._put((str(sample.key_expr), sample.payload.to_bytes(),
                   None if att is None else att.to_bytes(), time.time()))  # fmt: skip

    def _on_item(self, item) -> None:
        """A live sample ``trust`` took (``fleet.bus.screened``)."""
        if not item.deleted:
            self._put((item.key, item.payload, item.attachment, time.time()))

    def drain(self, timeout: float = 0.0) -> int:
        """Writes the queued samples (waiting up to ``timeout`` for the first); their count."""
        n = 0
        with self._lock:
            try:
                item = self._q.get(timeout=timeout) if timeout > 0 else self._q.get_nowait()
            except queue.Empty:
                return 0
            while True:
                self.sink.add(*item)
                n += 1
                try:
                    item = self._q.get_nowait()
                except queue.Empty:
                    return n

    def progress_line(self) -> str:
        line = self.sink.progress_line(time.monotonic() - self.t_start)
        line += f" | dropped {self.dropped}" if self.dropped else ""
        return line + (f" | refused {self.refused} unverified" if self.refused else "")

    def close(self) -> None:
        if self.sink.finished:
            return
        with contextlib.suppress(Exception):  # the session may be closed already
            self._sub.undeclare()
        self.drain()
        with self._lock:
            self.sink.finish()
            self._file.close()

    def __enter__(self) -> BusRecorder:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


async def record_async(session, site: str, path: str | Path,
                       duration: float | None = None) -> BusRecorder:  # fmt: skip
    """Records until ``duration`` or cancellation; the file is finished either way."""
    rec = BusRecorder(session, site, path)
    try:
        end = None if duration is None else time.monotonic() + duration
        while end is None or time.monotonic() < end:
            rec.drain()
            await asyncio.sleep(0.05)
    finally:
        rec.close()
    return rec


def _record(args: argparse.Namespace) -> int:
    from fleet.session import (
        LOCAL_ENDPOINT,
        SessionError,
        client_trust,
        session,
        settings_from_args,
    )

    settings = settings_from_args(args, default_connect=(LOCAL_ENDPOINT,))
    trust = client_trust(args, settings.site, "what is recorded")
    checked = trust if trust.sealer is not None else None  # without keys: all, as before
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    out = sys.stderr
    live = out.isatty() and not args.quiet
    try:
        with session(settings) as s, BusRecorder(s, settings.site, args.file, checked) as rec:
            # Ctrl-C from here on only asks to stop: an exception raised in the middle of
            # writing a record could leave a broken chunk behind.
            signal.signal(signal.SIGINT, lambda *_: stop.set())
            end = None if args.duration is None else time.monotonic() + args.duration
            last = time.monotonic()
            while not stop.is_set() and (end is None or time.monotonic() < end):
                rec.drain(timeout=0.1)
                now = time.monotonic()
                if not args.quiet and now - last >= 1.0:
                    last = now
                    print(("\r\x1b[2K" if live else "") + rec.progress_line(), file=out,
                          end="" if live else "\n", flush=True)  # fmt: skip
            rec.close()
            print(("\n" if live else "") + f"cellfleet: {args.file}: " + rec.progress_line(),
                  file=out)  # fmt: skip
    except SessionError as exc:
        print(f"cellfleet: error: {exc}", file=sys.stderr)
        return 1
    return 0


def _plot(args: argparse.Namespace) -> int:
    from mcap.exceptions import McapError

    from common.errors import BadInput
    from fleet.recording import history_from_recording, read_recording
    from sim.plots import write_plots

    path = Path(args.file)
    if not path.is_file():
        raise BadInput(f"{args.file}: no such file")
    try:
        with path.open("rb") as f:
            rec = read_recording(f)
        result = history_from_recording(rec)
    except (ValueError, McapError) as exc:
        raise BadInput(f"{args.file}: {exc}") from exc
    for p in write_plots(result, Path(args.out)):
        print(p)
    return 0
