"""The zenoh -> asyncio bridge every component is built on (docs/ARCHITECTURE.md).

zenoh calls its callbacks on its own threads; components live on one asyncio loop. Each
callback here only decodes the payload (msgspec, fast, never raising: a bad payload becomes a
:class:`~control.messages.BadMessage`, counted) and hands the result to the loop with
``loop.call_soon_threadsafe``. Everything else — component state, decisions, publishing —
happens on the loop thread, so components need no locks.

Two kinds of subscription, chosen by what the data means:

* :class:`Latest` — latest value wins, per key (poses, states, camera info): a reader always
  sees the freshest value and never a backlog. ``fetch=True`` also asks the current value of
  latched keys with a ``get``, so a late joiner starts from the present.
* :class:`Inbox` — a bounded queue of every sample in order (missions, commands, DELETEs).

Publishing: :class:`Publisher` encodes structs as ``application/json``; ``latched=True``
declares a queryable beside it that answers a plain ``get`` with the last value (and nothing
after a DELETE). :class:`LatchedTable` does the same for a family of keys
(``P/mission/*/state``) with one queryable. :meth:`Bus.serve` answers queries with an async
handler (``P/missions``). Liveliness: :meth:`Bus.token` and :class:`Alive`.

Typical component::

    bus = Bus(session, site)                       # inside the running loop
    poses = bus.latest(bus.keys.robot_pose("*"), Pose)
    cmd = bus.publisher(bus.keys.robot_cmd(rid), WheelCommand)
    state = bus.publisher(bus.keys.robot_state(rid), RobotState, latched=True)
    bus.token("controller", str(rid))              # declare last: "alive" = "ready"
    ...
    await poses.updated.wait(); poses.updated.clear(); p = poses.get(bus.keys.robot_pose(rid))
"""

from __future__ import annotations

import asyncio
import contextlib
import inspect
import logging
import struct
import threading
import time
from collections import deque
from collections.abc import Awaitable, Callable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import msgspec
import zenoh

from common.keys import SERVICES, Keys
from control.messages import BadMessage, decode, encode
from fleet.seal import Freshness, Sealer

log = logging.getLogger("cellfleet.bus")

T = TypeVar("T")
JSON = zenoh.Encoding.APPLICATION_JSON
RAW = bytes  # pass as the type to receive undecoded payload bytes as the value
# What a latched answer's seal carries after it: "L" and when the value was put (s, wall).
PUT_AT = struct.Struct("<1sd")


class WaitTimeout(TimeoutError):
    """A bounded wait ran out; the message says what was awaited."""


@dataclass(frozen=True, slots=True)
class Received(Generic[T]):
    """One sample as delivered to the loop. ``value`` is None for a DELETE or a bad payload
    (then ``error`` says why); for ``type=bytes`` it is the raw payload."""

    key: str
    value: T | None
    error: BadMessage | None
    deleted: bool
    payload: bytes
    attachment: bytes | None
    t_recv: float  # time.monotonic() when the callback ran

    @property
    def ok(self) -> bool:
        return self.error is None and not self.deleted


_last_decoded: tuple[Any, bytes, Any] | None = None  # see decode_shared


def decode_shared(type_: Any, payload: bytes) -> Any:
    """``decode(type_, payload)``, but the bytes the last call decoded are not decoded
    again: zenoh hands one sample to every subscriber of this process in turn (the
    controller's and the dashboard's pose boards, each radio gateway's batch, the mission
    manager and the status table). Messages are frozen, so the readers share the value.
    Thread-safe: the memo is one tuple, replaced whole."""
    global _last_decoded
    last = _last_decoded
    if last is not None and last[0] is type_ and last[1] == payload:
        return last[2]
    value = decode(type_, payload)
    _last_decoded = (type_, payload, value)
    return value


def direct(callback: Callable[[Any], None]) -> zenoh.handlers.Callback:
    """``callback`` run on the zenoh thread that receives the sample. zenoh-python's
    default runs each subscription's callback on a Python thread of its own, so every
    delivery is one more hand-over of the interpreter lock (and a thread per subscription).
    Only for callbacks that return at once and make no blocking zenoh call: ours screen,
    decode and post to the loop, or hand a batch to a radio gateway."""
    return zenoh.handlers.Callback(callback, indirect=False)


def _decode(type_: Any, payload: bytes) -> tuple[Any, BadMessage | None]:
    if type_ is bytes:
        return payload, None
    value = decode_shared(type_, payload)
    if isinstance(value, BadMessage):
        return None, value
    return value, None


def _received(type_: Any, sample: zenoh.Sample) -> Received[Any]:
    key = str(sample.key_expr)
    attachment = sample.attachment.to_bytes() if sample.attachment is not None else None
    now = time.monotonic()
    if sample.kind == zenoh.SampleKind.DELETE:
        return Received(key, None, None, True, b"", attachment, now)
    payload = sample.payload.to_bytes()
    value, error = _decode(type_, payload)
    return Received(key, value, error, False, payload, attachment, now)


class _Watchable:
    """Bounded waits on a condition that is re-checked after every update (no polling)."""

    def __init__(self, loop: asyncio.AbstractEventLoop) -> None:
        self._loop = loop
        self._waiters: list[tuple[Callable[[], bool], asyncio.Future[None]]] = []
        self.updated = asyncio.Event()  # set on every update; the single owner clears it
        self.version = 0

    def _notify(self) -> None:
        self.version += 1
        self.updated.set()
        for entry in list(self._waiters):
            predicate, fut = entry
            if fut.done():
                continue
            try:
                if predicate():
                    fut.set_result(None)
            except Exception as exc:  # a broken predicate fails its own wait, nothing else
                fut.set_exception(exc)

    async def wait_for(
        self, predicate: Callable[[], bool], timeout: float, what: str = "condition"
    ) -> None:
        """Returns once ``predicate()`` is true (checked now and after each update)."""
        if predicate():
            return
        fut: asyncio.Future[None] = self._loop.create_future()
        entry = (predicate, fut)
        self._waiters.append(entry)
        try:
            await asyncio.wait_for(fut, timeout)
        except TimeoutError:
            raise WaitTimeout(f"timed out after {timeout:.1f} s waiting for {what}") from None
        finally:
            self._waiters.remove(entry)


class Trust:
    """What a reader believes: the site's keys and the seals (``fleet.seal``) of its samples.

    The base of :class:`Bus`; a command-line tool with no loop uses it alone to check the
    answers of :func:`get_sync`. ``sealer`` None: nothing sealed, nothing checked (a lab
    without keys)."""

    def __init__(self, keys: Keys, sealer: Sealer | None = None) -> None:
        self.keys = keys
        self.sealer = sealer
        self.refused: dict[str, int] = {}  # samples not taken, by reason (wildcard, unsealed…)
        self.superseded = 0  # fetched values a newer seal on the same key outranked
        self._sealed_kinds: dict[str, str | None] = {}

    def sealed_kind(self, key: str) -> str | None:
        """The kind of ``key`` when it is one the components seal (and this bus has keys)."""
        if self.sealer is None:
            return None
        try:
            return self._sealed_kinds[key]
        except KeyError:
            pass
        kind = self.keys.kind_of(key)
        known = kind if kind is not None and SERVICES[kind].sealed else None
        if len(self._sealed_kinds) < 65536:
            self._sealed_kinds[key] = known
        return known

    def sealed(self, key: str) -> bool:
        """True when ``key`` is one the components seal (and this bus has keys)."""
        return self.sealed_kind(key) is not None

    def seal(
        self, key: str, payload: bytes, *, deleted: bool = False, extra: bytes = b""
    ) -> bytes | None:
        """The attachment a sample on ``key`` goes out with (None: not sealed); ``extra``
        (an unsealed kind's metadata) follows the seal, covered by it."""
        kind = self.sealed_kind(key)
        if kind is None:
            return None
        return self.sealer.seal(kind, key, payload, deleted=deleted, extra=extra)

    def refuse(self, key: str, reason: str) -> None:
        """Counts (and logs, sparingly) a sample that is not acted on."""
        n = self.refused[reason] = self.refused.get(reason, 0) + 1
        if n <= 10 or n % 1000 == 0:
            log.warning("refused a sample on %s: %s (%d so far)", key, reason, n)

    def screen(self, key: str, item: Received[Any] | None, fresh: Freshness | None) -> bool:
        """True when a live sample may be acted on: a concrete key (a put on a wildcard
        reaches every matching subscriber, so it is dropped) and, on sealed keys, a seal
        that is right, recent and not replayed."""
        if "*" in key:
            self.refuse(key, "wildcard")
            return False
        if fresh is not None and item is not None and (kind := self.sealed_kind(key)):
            problem = fresh.accept(kind, key, item.payload, item.attachment,
                                   deleted=item.deleted)  # fmt: skip
            if problem is not None:
                self.refuse(key, problem)
                return False
        return True

    def freshness(self) -> Freshness | None:
        """A replay guard for one subscription (None without a key)."""
        return None if self.sealer is None else Freshness(self.sealer)

    def vouched(self, key: str, item: Received[Any]) -> bool:
        """A fetched (latched) value: a concrete key and, on sealed keys, a right seal."""
        return self.vouch(key, item) is not None

    def vouch(self, key: str, item: Received[Any]) -> float | None:
        """A fetched value's rank, or None when it is not believed: a concrete key and, on
        sealed keys, a right seal made within the window (queryables re-seal each answer,
        so an old value served again is refused). The rank is when the value was put (the
        answer's seal says it, :data:`PUT_AT`; else the seal's time; 0 unsealed): among
        several answers for one key the newest value wins, whichever queryable answered
        last."""
        if "*" in key:
            self.refuse(key, "wildcard")
            return None
        kind = self.sealed_kind(key)
        if kind is None:
            return 0.0
        problem, info = self.sealer.check(kind, key, item.payload, item.attachment,
                                          deleted=item.deleted)  # fmt: skip
        if problem is None and not self.sealer.recent(info.t):
            problem = "stale"
        if problem is not None:
            self.refuse(key, problem)
            return None
        if len(info.extra) == PUT_AT.size and info.extra[:1] == b"L":
            return PUT_AT.unpack(info.extra)[1]
        return info.t

class Bus(Trust):
    """A process's handle on the bus: the session, the site's keys and the loop.

    Create it inside the running loop. Everything declared through it is undeclared by
    :meth:`close` (the session itself is closed by its owner, see ``fleet.session``).
    """

    def __init__(
        self,
        session: zenoh.Session,
        site: str = "lab",
        loop: asyncio.AbstractEventLoop | None = None,
        *,
        sealer: Sealer | None = None,
    ) -> None:
        super().__init__(Keys(site), sealer)
        self.session = session
        self.loop = loop or asyncio.get_running_loop()
        self._declared: list[Any] = []
        self._tasks: set[asyncio.Task[None]] = set()
        self._closed = False
        self.bad_messages = 0  # payloads that failed to decode, all subscriptions
        self.dropped = 0  # samples dropped by full inboxes

    # -- plumbing -----------------------------------------------------------------------

    def post(self, fn: Callable[..., Any], *args: Any) -> None:
        """Runs ``fn(*args)`` on the loop thread; silently dropped once closed."""
        if self._closed:
            return
        with contextlib.suppress(RuntimeError):  # loop closed: the process is going away
            self.loop.call_soon_threadsafe(fn, *args)

    def _track(self, entity: Any) -> Any:
        self._declared.append(entity)
        return entity

    def _forget(self, entity: Any) -> None:
        if entity in self._declared:
            self._declared.remove(entity)
        with contextlib.suppress(zenoh.ZError, RuntimeError):  # RuntimeError: see close()
            entity.undeclare()

    def _note_bad(self, item: Received[Any]) -> None:
        self.bad_messages += 1
        if self.bad_messages <= 20 or self.bad_messages % 1000 == 0:
            log.warning(
                "bad payload on %s: %s (%d so far)", item.key, item.error, self.bad_messages
            )

    def subscribe(
        self,
        keyexpr: str,
        type_: Any,
        deliver: Callable[[Received[Any]], None],
        *,
        skip: Callable[[str], bool] | None = None,
        on_thread: bool = False,
    ) -> zenoh.Subscriber[Any]:
        """Low level: ``deliver(received)`` runs on the loop for every sample that passes
        :meth:`screen`. ``skip(key)``, asked on zenoh's thread before anything is decoded,
        drops samples the reader gets otherwise (cheaply: no decode, no hop to the loop).
        ``on_thread``: ``deliver`` runs on zenoh's thread instead, at once (no wake-up of
        the loop, ~0.3 ms on this kind of machine); it must be thread-safe, return soon
        and make no blocking zenoh call (a put is not one)."""
        fresh = self.freshness()

        def callback(sample: zenoh.Sample) -> None:
            try:
                if skip is not None and skip(str(sample.key_expr)):
                    return
                item = _received(type_, sample)
                if not self.screen(item.key, item, fresh):
                    return
            except Exception:  # never raise into zenoh's thread
                log.exception("undecodable sample on %s", keyexpr)
                return
            if not on_thread:
                self.post(deliver, item)
                return
            try:
                deliver(item)
            except Exception:  # never raise into zenoh's thread
                log.exception("delivering a sample on %s failed", keyexpr)

        return self._track(self.session.declare_subscriber(keyexpr, direct(callback)))

    # -- subscriptions ------------------------------------------------------------------

    def latest(
        self,
        keyexpr: str,
        type_: Any,
        *,
        fetch: bool = False,
        skip: Callable[[str], bool] | None = None,
    ) -> Latest[Any]:
        """Latest value per key under ``keyexpr``; ``fetch`` also gets the latched values;
        ``skip(key)`` drops live samples before they are decoded (:meth:`subscribe`)."""
        return Latest(self, keyexpr, type_, fetch=fetch, skip=skip)

    def inbox(self, keyexpr: str, type_: Any, *, maxsize: int = 1024) -> Inbox[Any]:
        """Every sample under ``keyexpr`` (PUT and DELETE), in order, bounded."""
        return Inbox(self, keyexpr, type_, maxsize=maxsize)

    def alive(self, component: str = "*", name: str = "*") -> Alive:
        """The liveliness tokens present under ``component``/``name`` (history included)."""
        return Alive(self, component, name)

    # -- publishing ---------------------------------------------------------------------

    def publisher(
        self,
        key: str,
        type_: Any = None,
        *,
        latched: bool = False,
        express: bool = False,
        skip_unmatched: bool = False,
    ) -> Publisher[Any]:
        """A JSON publisher on one key; ``latched`` answers ``get`` with the last value;
        ``skip_unmatched`` (streams only) puts nothing while no subscriber matches."""
        if skip_unmatched and latched:
            raise ValueError(f"{key}: a latched value is put whether or not anyone listens")
        return Publisher(self, key, type_, latched=latched, express=express,
                         skip_unmatched=skip_unmatched)  # fmt: skip

    def put_many(self, items: list[tuple[Publisher[Any], Any]]) -> None:
        """Puts each message on its publisher, the sealed ones together under one tree seal
        per signing role (``Sealer.seal_tree``: one signature for a step's robot states, or
        for a command batch and its per-robot views)."""
        pending: dict[str | None, list[tuple[Publisher[Any], bytes, str | None]]] = {}
        for pub, msg in items:
            if pub._unmatched():  # (a stream nobody reads: not even encoded)
                continue
            if pub.type is not None and msg is not None and not isinstance(msg, pub.type):
                raise TypeError(f"{pub.key}: expected {pub.type!r}, got {type(msg).__name__}")
            kind = self.sealed_kind(pub.key)
            role = None if kind is None else self.sealer.signing_role(kind, pub.key)
            pending.setdefault(role, []).append((pub, encode(msg), kind))
        for role, puts in pending.items():  # one tree per signing role
            if role is None:
                seals: list[bytes | None] = [None] * len(puts)
            elif len(puts) == 1:
                seals = [self.sealer.seal(puts[0][2], puts[0][0].key, puts[0][1])]
            else:
                seals = self.sealer.seal_tree(role, [(pub.key, data) for pub, data, _ in puts])
            for (pub, data, _kind), seal in zip(puts, seals, strict=True):
                pub._put(data, seal, sealed=True)

    def latched_table(self, keyexpr: str) -> LatchedTable:
        """Latched values for a family of keys under ``keyexpr`` (one queryable for all)."""
        return LatchedTable(self, keyexpr)

    def serve(
        self, keyexpr: str, handler: Callable[[Request], Awaitable[Any] | Any]
    ) -> zenoh.Queryable[Any]:
        """Answers queries on ``keyexpr`` with ``handler(request)`` run on the loop.

        The handler returns a struct / None (encoded as JSON) or bytes; an exception is sent
        back as a reply error with its message, and logged.
        """

        def callback(query: zenoh.Query) -> None:
            try:
                payload = query.payload.to_bytes() if query.payload is not None else b""
                req = Request(str(query.key_expr), payload, str(query.parameters))
            except Exception:
                log.exception("unreadable query on %s", keyexpr)
                query.drop()
                return
            self.post(self._spawn_answer, query, req, handler)

        return self._track(self.session.declare_queryable(keyexpr, callback))

    def _spawn_answer(
        self, query: zenoh.Query, req: Request, handler: Callable[[Request], Any]
    ) -> None:
        task = self.loop.create_task(self._answer(query, req, handler))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _answer(
        self, query: zenoh.Query, req: Request, handler: Callable[[Request], Any]
    ) -> None:
        try:
            result = handler(req)
            if inspect.isawaitable(result):
                result = await result
            data = result if isinstance(result, bytes) else encode(result)
            key = str(query.key_expr)  # (a reader refuses an answer on a wildcard key)
            query.reply(key, data, encoding=JSON, attachment=self.seal(key, data))
        except zenoh.ZError as exc:  # the querier or the session went away
            log.debug("reply on %s failed: %s", req.key, exc)
        except Exception as exc:
            log.exception("query handler on %s failed", req.key)
            with contextlib.suppress(zenoh.ZError):
                query.reply_err(f"{type(exc).__name__}: {exc}".encode())
        finally:
            query.drop()

    # -- liveliness ---------------------------------------------------------------------

    def token(self, component: str, name: str) -> zenoh.LivelinessToken:
        """Declares ``@cellfleet_lv/<site>/<component>/<name>``; declare it last in startup,
        so that seeing it means every subscription of the component is in place."""
        return self._track(
            self.session.liveliness().declare_token(self.keys.liveliness(component, name))
        )

    async def wait_alive(self, component: str, name: str, timeout: float = 5.0) -> None:
        """Waits until the token ``component``/``name`` is present."""
        alive = self.alive(component, name)
        try:
            await alive.wait_present(component, name, timeout)
        finally:
            alive.close()

    # -- queries ------------------------------------------------------------------------

    async def get(
        self, selector: str, type_: Any, *, payload: bytes | None = None, timeout: float = 2.0
    ) -> list[Received[Any]]:
        """Every reply to ``get(selector)`` (no consolidation), decoded; errors as BadMessage."""
        done: asyncio.Future[None] = self.loop.create_future()
        picked = Newest(self)

        def on_reply(reply: zenoh.Reply) -> None:
            try:
                picked.offer(_reply_item(type_, reply))
            except Exception:
                log.exception("unreadable reply to %s", selector)

        def on_done() -> None:
            self.post(lambda: done.done() or done.set_result(None))

        self.session.get(
            selector,
            zenoh.handlers.Callback(on_reply, on_done),
            payload=payload,
            encoding=JSON if payload is not None else None,
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=timeout,
        )
        with contextlib.suppress(TimeoutError):  # zenoh's own timeout fires first
            await asyncio.wait_for(done, timeout + 1.0)
        return picked.items()

    async def wait_value(
        self,
        keyexpr: str,
        type_: Any,
        predicate: Callable[[Any], bool] = lambda _v: True,
        *,
        timeout: float = 5.0,
        fetch: bool = True,
    ) -> Any:
        """The first value under ``keyexpr`` (live or latched) for which ``predicate`` holds."""
        latest = self.latest(keyexpr, type_, fetch=fetch)
        found: list[Any] = []

        def match() -> bool:
            for item in latest.items.values():
                if item.ok and predicate(item.value):
                    found.append(item.value)
                    return True
            return False

        try:
            await latest.wait_for(match, timeout, f"a matching value on {keyexpr}")
        finally:
            latest.close()
        return found[0]

    # -- teardown -----------------------------------------------------------------------

    def close(self) -> None:
        """Undeclares everything declared through this bus (newest first)."""
        self._closed = True
        for task in list(self._tasks):
            task.cancel()
        while self._declared:
            entity = self._declared.pop()
            # RuntimeError: zenoh-python refuses an undeclare while one of its threads still
            # holds the entity (a callback in flight); teardown must not raise for it.
            with contextlib.suppress(zenoh.ZError, RuntimeError):
                entity.undeclare()

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()


def _reply_item(type_: Any, reply: zenoh.Reply) -> Received[Any]:
    now = time.monotonic()
    ok = reply.ok
    if ok is None:
        err = reply.err
        text = err.payload.to_bytes().decode("utf-8", "replace") if err is not None else ""
        return Received(
            "", None, BadMessage("<reply>", text, "reply_error"), False, text.encode(), None, now
        )
    return _received(type_, ok)


@dataclass(frozen=True, slots=True)
class Request:
    """A query as seen by a :meth:`Bus.serve` handler."""

    key: str
    payload: bytes
    parameters: str


class Newest:
    """The believed answers of one ``get``: per key the one with the newest value (the
    others counted in ``superseded``), and, without keys, every reply error. zenoh's
    threads offer; the owner reads once the get is done."""

    def __init__(self, trust: Trust) -> None:
        self.trust = trust
        self._lock = threading.Lock()
        self._best: dict[str, tuple[float, Received[Any]]] = {}
        self._errors: list[Received[Any]] = []

    def offer(self, item: Received[Any]) -> None:
        if not item.key:  # a reply error: it carries no seal, so with keys it is not believed
            if self.trust.sealer is not None:
                self.trust.refuse("<reply error>", "unsealed")
                return
            with self._lock:
                self._errors.append(item)
            return
        rank = self.trust.vouch(item.key, item)
        if rank is None:
            return
        with self._lock:
            have = self._best.get(item.key)
            if have is None or rank > have[0]:
                self._best[item.key] = (rank, item)
            if have is not None:
                self.trust.superseded += 1

    def items(self) -> list[Received[Any]]:
        with self._lock:
            return self._errors + [item for _rank, item in self._best.values()]


class Latest(_Watchable, Generic[T]):
    """Latest value per key of a key expression (latest wins; a DELETE removes the key).

    ``items`` maps key -> :class:`Received` of the last good sample; bad payloads are counted
    in ``errors`` (the previous good value stays). With ``fetch`` the current latched values
    are requested once; a live sample that arrived first is never overwritten by them, and
    ``fetched`` is set when that request has finished.
    """

    def __init__(
        self,
        bus: Bus,
        keyexpr: str,
        type_: Any,
        *,
        fetch: bool = False,
        skip: Callable[[str], bool] | None = None,
    ) -> None:
        super().__init__(bus.loop)
        self.bus, self.keyexpr, self.type = bus, keyexpr, type_
        self.items: dict[str, Received[T]] = {}
        self.errors = 0
        self.last_error: Received[T] | None = None
        self.fetched = asyncio.Event()
        self._live: set[str] = set()
        self._skip = skip
        self._sub: zenoh.Subscriber[Any] | None = bus.subscribe(
            keyexpr, type_, self._on_live, skip=skip
        )
        if fetch:
            self._fetch()
        else:
            self.fetched.set()

    def _fetch(self) -> None:
        picked = Newest(self.bus)

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is None:
                return
            try:
                picked.offer(_received(self.type, reply.ok))
            except Exception:
                log.exception("unreadable latched value on %s", self.keyexpr)

        def on_done() -> None:  # only the newest answer per key is applied
            for item in picked.items():
                self.bus.post(self._on_fetched, item)
            self.bus.post(self.fetched.set)

        self.bus.session.get(
            self.keyexpr,
            zenoh.handlers.Callback(on_reply, on_done),
            consolidation=zenoh.ConsolidationMode.NONE,
            timeout=2.0,
        )

    def _apply(self, item: Received[T]) -> None:
        if item.deleted:
            self.items.pop(item.key, None)
        elif item.error is not None:
            self.errors += 1
            self.last_error = item
            self.bus._note_bad(item)
        else:
            self.items[item.key] = item
        self._notify()

    def _on_live(self, item: Received[T]) -> None:
        self._live.add(item.key)
        self._apply(item)

    def _on_fetched(self, item: Received[T]) -> None:
        if item.key not in self._live:
            self._apply(item)

    def get(self, key: str) -> T | None:
        """The latest good value of ``key`` (None if none, or if the value is JSON null)."""
        item = self.items.get(key)
        return None if item is None else item.value

    def values(self) -> dict[str, T]:
        return {k: v.value for k, v in self.items.items() if v.value is not None}

    @property
    def paused(self) -> bool:
        return self._sub is None

    def pause(self) -> None:
        """Undeclares the subscription (the values stay): nothing is delivered, and
        publishers that skip unmatched puts stop putting. :meth:`resume` declares it again."""
        if self._sub is not None:
            sub, self._sub = self._sub, None
            self.bus._forget(sub)

    def resume(self) -> None:
        if self._sub is None:
            self._sub = self.bus.subscribe(self.keyexpr, self.type, self._on_live, skip=self._skip)

    def close(self) -> None:
        self.pause()


class Inbox(_Watchable, Generic[T]):
    """Every sample under a key expression, in arrival order, bounded by ``maxsize``.

    When full, ``overflow`` decides which sample does not make it: ``"drop_oldest"`` (the
    default: the freshest samples matter most) or ``"refuse"`` (the newcomer: what has
    waited keeps its place and its order). That sample is counted in ``dropped`` and, if
    ``on_overflow`` is given, handed to it on the loop, so an owner that must answer every
    sample (the mission service) never loses one silently."""

    OVERFLOW = ("drop_oldest", "refuse")

    def __init__(
        self,
        bus: Bus,
        keyexpr: str,
        type_: Any,
        *,
        maxsize: int = 1024,
        overflow: str = "drop_oldest",  # or "refuse"
        on_overflow: Callable[[Received[T]], None] | None = None,
    ) -> None:
        if overflow not in self.OVERFLOW:
            raise ValueError(f"overflow must be one of {', '.join(self.OVERFLOW)}")
        super().__init__(bus.loop)
        self.bus, self.keyexpr = bus, keyexpr
        self._items: deque[Received[T]] = deque()
        self._waiting: dict[str, int] = {}  # key -> samples of it in _items (take() is O(1))
        self._maxsize = maxsize
        self._overflow, self._on_overflow = overflow, on_overflow
        self.dropped = 0
        self._sub = bus.subscribe(keyexpr, type_, self._on_sample)

    def _on_sample(self, item: Received[T]) -> None:
        if item.error is not None:
            self.bus._note_bad(item)
        if len(self._items) < self._maxsize:
            self._push(item)
            self._notify()
            return
        self.dropped += 1
        self.bus.dropped += 1
        if self._overflow == "drop_oldest":
            lost = self._pop()
            self._push(item)
            self._notify()
        else:
            lost = item
        if self._on_overflow is not None:
            try:
                self._on_overflow(lost)
            except Exception:  # the owner's problem must not break delivery
                log.exception("overflow handler of %s failed", self.keyexpr)

    def _push(self, item: Received[T]) -> None:
        self._items.append(item)
        self._waiting[item.key] = self._waiting.get(item.key, 0) + 1

    def _pop(self) -> Received[T]:
        item = self._items.popleft()
        n = self._waiting.pop(item.key) - 1
        if n:
            self._waiting[item.key] = n
        return item

    def take(self, key: str) -> list[Received[T]]:
        """Removes and returns the waiting samples of ``key``, oldest first; lets an owner
        act on a sample out of turn without reordering it against its own key. O(1) when
        none waits, O(len) otherwise."""
        if not self._waiting.pop(key, 0):
            return []
        mine = [it for it in self._items if it.key == key]
        self._items = deque(it for it in self._items if it.key != key)
        return mine

    def __len__(self) -> int:
        return len(self._items)

    def get_nowait(self) -> Received[T] | None:
        return self._pop() if self._items else None

    async def get(self) -> Received[T]:
        """The next sample, waiting as long as needed (cancel to stop)."""
        while not self._items:
            self.updated.clear()
            await self.updated.wait()
        return self._pop()

    def close(self) -> None:
        self.bus._forget(self._sub)


class Alive(_Watchable):
    """Liveliness tokens present under ``@cellfleet_lv/<site>/<component>/<name>``."""

    def __init__(self, bus: Bus, component: str = "*", name: str = "*") -> None:
        super().__init__(bus.loop)
        self.bus = bus
        self.present: set[tuple[str, str]] = set()
        keyexpr = bus.keys.liveliness(component, name)

        def callback(sample: zenoh.Sample) -> None:
            key = str(sample.key_expr)
            gone = sample.kind == zenoh.SampleKind.DELETE
            bus.post(self._on_token, key, gone)

        self._sub = bus._track(
            bus.session.liveliness().declare_subscriber(keyexpr, direct(callback), history=True)
        )

    def _on_token(self, key: str, gone: bool) -> None:
        parts = self.bus.keys.liveliness_parts(key)
        if parts is None:
            return
        if gone:
            self.present.discard(parts)
        else:
            self.present.add(parts)
        self._notify()

    async def wait_present(self, component: str, name: str, timeout: float = 5.0) -> None:
        await self.wait_for(
            lambda: (component, name) in self.present, timeout, f"liveliness of {component}/{name}"
        )

    async def wait_absent(self, component: str, name: str, timeout: float = 5.0) -> None:
        await self.wait_for(
            lambda: (component, name) not in self.present, timeout, f"{component}/{name} to go away"
        )

    def close(self) -> None:
        self.bus._forget(self._sub)


class _Latch:
    """Thread-safe key -> payload map answering gets (zenoh threads read, the loop writes).
    Each answer is sealed afresh (``trust.seal``: a new time and counter), so an answer
    captured and served again later by someone else is stale by then."""

    def __init__(self, trust: Trust) -> None:
        self._trust = trust
        self._lock = threading.Lock()
        self._values: dict[str, tuple[bytes, bytes | None, bytes]] = {}

    def set(self, key: str, payload: bytes | None, attachment: bytes | None = None) -> None:
        put_at = PUT_AT.pack(b"L", time.time())  # when the value was put: its rank
        with self._lock:
            if payload is None:
                self._values.pop(key, None)
            else:
                self._values[key] = (payload, attachment, put_at)

    def snapshot(self) -> dict[str, bytes]:
        with self._lock:
            return {k: v[0] for k, v in self._values.items()}

    def answer(self, query: zenoh.Query) -> None:
        try:
            wanted = query.key_expr
            with self._lock:
                values = list(self._values.items())
            for key, (payload, attachment, put_at) in values:
                if wanted.intersects(zenoh.KeyExpr(key)):
                    seal = self._trust.seal(key, payload, extra=put_at)
                    query.reply(key, payload, encoding=JSON,
                                attachment=attachment if seal is None else seal)  # fmt: skip
        except zenoh.ZError as exc:
            log.debug("latched reply failed: %s", exc)
        except Exception:
            log.exception("latched reply failed")
        finally:
            query.drop()


class Publisher(Generic[T]):
    """JSON publisher on one key. ``put(None)`` publishes JSON ``null``."""

    def __init__(
        self,
        bus: Bus,
        key: str,
        type_: Any = None,
        *,
        latched: bool = False,
        express: bool = False,
        skip_unmatched: bool = False,
    ) -> None:
        self.bus, self.key, self.type, self.latched = bus, key, type_, latched
        # A put nobody subscribes to is skipped: in a busy process each put costs a hand-over
        # of the interpreter lock. Whether anyone subscribes is kept up to date by zenoh's
        # matching listener, so asking costs no call into zenoh (itself a hand-over).
        self.skip_unmatched = skip_unmatched
        self.skipped = 0
        congestion = zenoh.CongestionControl.BLOCK if latched else zenoh.CongestionControl.DROP
        self._pub = bus._track(
            bus.session.declare_publisher(
                key, encoding=JSON, congestion_control=congestion, express=express
            )
        )
        self._matching = True
        if skip_unmatched:
            bus._track(self._pub.declare_matching_listener(direct(self._on_matching)))
            self._matching = self._pub.matching_status.matching  # now, after the listener
        self._latch: _Latch | None = None
        if latched:
            self._latch = _Latch(bus)
            bus._track(bus.session.declare_queryable(key, self._latch.answer))
        self.count = 0

    def put(self, msg: T | None, *, attachment: bytes | None = None) -> None:
        if self.type is not None and msg is not None and not isinstance(msg, self.type):
            raise TypeError(f"{self.key}: expected {self.type!r}, got {type(msg).__name__}")
        if not self._unmatched():  # else not even encoded
            self._put(encode(msg), attachment)

    def _on_matching(self, status: zenoh.MatchingStatus) -> None:
        self._matching = status.matching  # zenoh's thread

    def _unmatched(self) -> bool:
        if not self._matching:
            self.skipped += 1
            return True
        return False

    def put_raw(self, payload: bytes, *, attachment: bytes | None = None) -> None:
        if not self._unmatched():
            self._put(payload, attachment)

    def _put(self, payload: bytes, attachment: bytes | None, *, sealed: bool = False) -> None:
        """``sealed``: ``attachment`` is the seal already (``Bus.put_many``)."""
        seal = None if sealed else self.bus.seal(self.key, payload, extra=attachment or b"")
        if seal is not None:  # (what the attachment held follows the seal)
            attachment = seal
        if self._latch is not None:
            self._latch.set(self.key, payload, attachment)
        self._pub.put(payload, attachment=attachment)
        self.count += 1

    def delete(self) -> None:
        """Removes the value: subscribers see a DELETE, a ``get`` answers nothing."""
        if self._latch is not None:
            self._latch.set(self.key, None)
        self._pub.delete(attachment=self.bus.seal(self.key, b"", deleted=True))

    @property
    def last(self) -> bytes | None:
        return None if self._latch is None else self._latch.snapshot().get(self.key)


class LatchedTable:
    """Latched values for many keys under one key expression, e.g. every mission's state."""

    def __init__(self, bus: Bus, keyexpr: str) -> None:
        self.bus, self.keyexpr = bus, keyexpr
        self._latch = _Latch(bus)
        self._space = zenoh.KeyExpr(keyexpr)
        bus._track(bus.session.declare_queryable(keyexpr, self._latch.answer))

    def put(self, key: str, msg: Any, *, attachment: bytes | None = None) -> None:
        payload = msg if isinstance(msg, bytes) else encode(msg)
        if not self._space.includes(zenoh.KeyExpr(key)):
            raise ValueError(f"{key} is not under {self.keyexpr}")
        seal = self.bus.seal(key, payload, extra=attachment or b"")
        if seal is not None:  # (what the attachment held follows the seal)
            attachment = seal
        self._latch.set(key, payload, attachment)
        self.bus.session.put(
            key,
            payload,
            encoding=JSON,
            attachment=attachment,
            congestion_control=zenoh.CongestionControl.BLOCK,
        )

    def delete(self, key: str) -> None:
        self._latch.set(key, None)
        self.bus.session.delete(key, attachment=self.bus.seal(key, b"", deleted=True))

    def keys(self) -> list[str]:
        return sorted(self._latch.snapshot())


# ------------------------------------------------------------------------- synchronous use


def get_sync(
    session: zenoh.Session,
    selector: str,
    type_: Any,
    *,
    payload: bytes | None = None,
    timeout: float = 2.0,
    trust: Trust | None = None,
) -> list[Received[Any]]:
    """Blocking ``get`` for command-line tools (no loop): every reply, decoded; with
    ``trust`` only the believed ones, the newest seal per key (:class:`Newest`)."""
    replies = session.get(
        selector,
        payload=payload,
        encoding=JSON if payload is not None else None,
        consolidation=zenoh.ConsolidationMode.NONE,
        timeout=timeout,
    )
    items = [_reply_item(type_, r) for r in replies]
    if trust is None:
        return items
    picked = Newest(trust)
    for item in items:
        picked.offer(item)
    return picked.items()


class QuietTrust(Trust):
    """A one-shot command's :class:`Trust`: what it does not believe is counted in
    ``refused`` and not logged (its stderr is for its own lines; its answer says how many
    were not believed when that is why it has none)."""

    def refuse(self, key: str, reason: str) -> None:
        self.refused[reason] = self.refused.get(reason, 0) + 1


def screened(
    trust: Trust,
    type_: Any,
    deliver: Callable[[Received[Any]], None],
    *,
    fetched: bool = False,
) -> Callable[[zenoh.Sample], None]:
    """A subscriber callback for a tool with no loop: each sample is decoded and screened
    like :meth:`Bus.subscribe`'s (:meth:`Trust.screen`, one replay guard for this
    subscription); ``deliver(item)`` runs on zenoh's thread for the samples taken.
    ``fetched``: the samples are the answers of a ``get`` (``reply.ok``), checked as
    :meth:`Trust.vouch` checks a latched value."""
    fresh = None if fetched else trust.freshness()

    def callback(sample: zenoh.Sample) -> None:
        try:
            item = _received(type_, sample)
            if (trust.vouch(item.key, item) is not None if fetched
                    else trust.screen(item.key, item, fresh)):  # fmt: skip
                deliver(item)
        except Exception:  # never raise into zenoh's thread
            log.exception("undeliverable sample on %s", sample.key_expr)

    return callback


def json_payload(msg: msgspec.Struct | dict[str, Any] | list[Any] | None) -> bytes:
    """JSON bytes of a struct or plain data (for tools that build payloads by hand)."""
    return encode(msg)
