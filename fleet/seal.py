"""Seals: every message a cellfleet component acts on is signed by the role that writes it.

Each component role (vision, controller, missions, radio, world) signs with its own Ed25519
key; every host and operator holds the site's public keys, one file listing them per role
(docs/SECURITY.md). So a client can verify and cannot forge, and a stolen vision key cannot
sign an assignment: a seal counts only when its role is one that writes that kind of key
(:func:`writers`, from the role table of ``fleet.acl``).

A seal is the zenoh attachment of the sample, optionally followed by unsealed-kind metadata
(``extra``, e.g. a camera frame's ``{t, seq}``), which the signature covers too::

    magic "CS2" | role (u8) | sender (8 random bytes per process) | counter (u64) |
    time (f64, sender's wall clock) | Ed25519 signature (64) | extra

    signed: header | "P" or "D" | key expression | 0 | len(extra) (u32) | extra |
            SHA-256(payload)

Samples published together (a step's robot states) may share one signature instead: each
carries a *tree seal*, magic ``CSM``, the same header, the signature of the root of a Merkle
tree over the samples, its leaf index and count (u16 each) and the sibling hashes from its
leaf up (32 bytes each)::

    leaf = SHA-256(0 | index (u16) | "P" | key | 0 | SHA-256(payload))
    node = SHA-256(1 | left | right)        (an odd last node goes up as it is)
    signed: header | "M" | root

A receiver accepts a live sample when the signature is right for a writing role, its time is
within ``window_s`` of the receiver's clock, and its counter is above the last one it took
from that sender on that key. A latched value fetched with a ``get`` is re-sealed by the
answering queryable, so it too must be recent (``fleet.bus``). Verification state is per
subscription, so two readers of a sample both take it.
"""

from __future__ import annotations

import hashlib
import itertools
import os
import re
import stat
import struct
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from cryptography.exceptions import InvalidSignature
from cryptography.hazmat.primitives.asymmetric.ed25519 import (
    Ed25519PrivateKey,
    Ed25519PublicKey,
)
from cryptography.hazmat.primitives.serialization import Encoding, PublicFormat

from common.errors import BadInput

MAGIC = b"CS2"
TREE_MAGIC = b"CSM"  # one signature over a Merkle tree of several samples (Sealer.seal_many)
_HEADER = struct.Struct("<3sB8sQd")
SIG_LEN = 64
SEAL_LEN = _HEADER.size + SIG_LEN
_PLACE = struct.Struct("<HH")  # a tree seal's leaf index and leaf count
DEFAULT_WINDOW_S = 5.0
MAX_WINDOW_S = 30.0  # a wider window lets a captured value be replayed for longer
MAX_KEY_FILE = 4096  # bytes; a key file is ~100
MEMO_ENTRIES = 512  # signatures made or checked lately: a step's states and batches fit
# The roles that sign, by the number their seals carry (wire format: append, never reorder).
SIGNING_ROLES = ("vision", "controller", "missions", "radio", "world")
PUBLIC_KEYS_FILE = "site.pub"
_HEX64 = re.compile(r"[0-9a-fA-F]{64}")
# Public keys that verify forged signatures (small-order points): never a role's key.
_DEGENERATE = {bytes(32), b"\x01" + bytes(31), b"\xec" + b"\xff" * 30 + b"\x7f"}


@cache
def writers(kind: str) -> frozenset[str]:
    """The roles whose seal counts on keys of ``kind``: those that put or serve it."""
    from fleet.acl import ROLES

    return frozenset(
        r.name for r in ROLES.values() if r.name in SIGNING_ROLES and kind in r.put + r.serve
    )


@dataclass(frozen=True, slots=True)
class SealInfo:
    """What a valid seal says: who made it, in which order, when, and what it carries."""

    role: str
    sender: bytes
    counter: int
    t: float
    extra: bytes


class Sealer:
    """Signs with the roles this process runs and checks with the site's public keys
    (thread-safe). ``signing`` maps role -> private key; a client's sealer has none."""

    def __init__(
        self,
        public: Mapping[str, Ed25519PublicKey],
        signing: Mapping[str, Ed25519PrivateKey] | None = None,
        *,
        window_s: float = DEFAULT_WINDOW_S,
        clock: Callable[[], float] = time.time,
    ) -> None:
        if not 0.0 < window_s <= MAX_WINDOW_S:
            raise ValueError(f"security.window_s: {window_s} s, must be in (0, {MAX_WINDOW_S}]")
        self.public = dict(public)
        self.signing = dict(signing or {})
        for role, private in self.signing.items():
            if role not in SIGNING_ROLES:
                raise ValueError(f"{role!r} is not a signing role ({', '.join(SIGNING_ROLES)})")
            if _raw(private.public_key()) != _raw(self.public.get(role)):
                raise BadInput(f"the private key of {role} does not match the site's public key")
        self.sender = os.urandom(8)
        self.window_s = window_s
        self.clock = clock
        self._counter = itertools.count(1)
        self._lock = threading.Lock()
        self._checked: OrderedDict[bytes, tuple[str, bool, bytes, bytes, tuple]] = OrderedDict()

    @classmethod
    def random(cls, roles: Iterable[str] = SIGNING_ROLES, **kw) -> Sealer:
        """Keys nobody else has, every role's: for one process that runs every component."""
        signing = {r: Ed25519PrivateKey.generate() for r in roles}
        return cls({r: k.public_key() for r, k in signing.items()}, signing, **kw)

    def role_for(self, kind: str) -> str | None:
        """The role this process signs ``kind`` with (None: it holds none that writes it)."""
        for role in self.signing:
            if role in writers(kind):
                return role
        return None

    def signing_role(self, kind: str, key: str) -> str:
        """:meth:`role_for`, or ValueError naming ``key`` when this process holds none."""
        role = self.role_for(kind)
        if role is None:
            raise ValueError(f"{key}: this process holds no key of a role that writes {kind} "
                             f"({', '.join(sorted(writers(kind))) or 'none'})")  # fmt: skip
        return role

    def seal(
        self, kind: str, key: str, payload: bytes, *, deleted: bool = False, extra: bytes = b""
    ) -> bytes:
        """The attachment that vouches for ``payload`` on ``key`` (a key of ``kind``)."""
        role = self.signing_role(kind, key)
        with self._lock:
            counter = next(self._counter)
        header = _HEADER.pack(MAGIC, SIGNING_ROLES.index(role), self.sender, counter,
                              self.clock())  # fmt: skip
        signature = self.signing[role].sign(_message(header, deleted, key, payload, extra))
        attachment = header + signature + extra
        # this process's own readers of it (a radio beside the controller) need not verify
        info = SealInfo(role, self.sender, counter, _HEADER.unpack(header)[4], extra)
        self._remember(signature, (key, deleted, payload, attachment, (None, info)))
        return attachment

    def seal_many(self, kind: str, items: list[tuple[str, bytes]]) -> list[bytes]:
        """Tree seals for several puts of ``kind`` (key, payload) made together: one
        signature for all, each sample still verifiable alone (a step's 64 robot states
        cost one signature, not 64)."""
        if len(items) < 2:
            return [self.seal(kind, key, payload) for key, payload in items]
        return self.seal_tree(self.signing_role(kind, items[0][0]), items)

    def seal_tree(self, role: str, items: list[tuple[str, bytes]]) -> list[bytes]:
        """:meth:`seal_many` for samples of any kinds ``role`` writes (a command batch and
        its per-robot views); the reader checks each key's kind against the role."""
        if len(items) > 0xFFFF:
            raise ValueError("seal_many: at most 65535 samples")
        with self._lock:
            counter = next(self._counter)
        header = _HEADER.pack(TREE_MAGIC, SIGNING_ROLES.index(role), self.sender, counter,
                              self.clock())  # fmt: skip
        levels = [[_leaf(i, key, payload) for i, (key, payload) in enumerate(items)]]
        while len(levels[-1]) > 1:
            below = levels[-1]
            levels.append([_node(below[j], below[j + 1]) if j + 1 < len(below) else below[j]
                           for j in range(0, len(below), 2)])  # fmt: skip
        root = levels[-1][0]
        signature = self.signing[role].sign(header + b"M" + root)
        head = header + signature
        info = SealInfo(role, self.sender, counter, _HEADER.unpack(header)[4], b"")
        self._remember(head, (root, (None, info)))
        out = []
        for i in range(len(items)):
            proof, j = [], i
            for level in levels[:-1]:
                sibling = j ^ 1
                if sibling < len(level):
                    proof.append(level[sibling])
                j //= 2
            out.append(head + _PLACE.pack(i, len(items)) + b"".join(proof))
        return out

    def check(
        self, kind: str, key: str, payload: bytes, attachment: bytes | None, *,
        deleted: bool = False,
    ) -> tuple[str | None, SealInfo | None]:  # fmt: skip
        """(problem or None, what the seal says): the signature only; freshness is
        :class:`Freshness`'s job. A sample that several readers of this process check (the
        radios' batch) is verified once, and one this process sealed not at all."""
        if attachment is not None and attachment[:3] == TREE_MAGIC:
            problem, info = self._check_tree(key, payload, attachment, deleted)
        else:
            problem, info = self._check_one(key, payload, attachment, deleted)
        if info is not None and info.role not in writers(kind):
            return "wrong_role", None  # (after the memo: it is per signature, not per kind)
        return problem, info

    def _check_one(
        self, key: str, payload: bytes, attachment: bytes | None, deleted: bool
    ) -> tuple[str | None, SealInfo | None]:
        if attachment is None or len(attachment) < SEAL_LEN or attachment[:3] != MAGIC:
            return "unsealed", None
        signature = attachment[_HEADER.size : SEAL_LEN]
        with self._lock:
            memo = self._checked.get(signature)
        if memo is not None and memo[:4] == (key, deleted, payload, attachment):
            problem, info = memo[4]
        else:
            problem, info = self._verify(key, payload, attachment, deleted)
            self._remember(signature, (key, deleted, payload, attachment, (problem, info)))
        return problem, info

    def _check_tree(
        self, key: str, payload: bytes, attachment: bytes, deleted: bool
    ) -> tuple[str | None, SealInfo | None]:
        """A tree seal: the sample's leaf and its proof give the root; the root's signature
        is verified once per tree (the memo), whichever of its samples comes first."""
        if deleted or len(attachment) < SEAL_LEN + _PLACE.size:
            return "bad_seal", None
        index, count = _PLACE.unpack_from(attachment, SEAL_LEN)
        proof = attachment[SEAL_LEN + _PLACE.size :]
        if not index < count or len(proof) % 32:
            return "bad_seal", None
        hashes = [proof[k : k + 32] for k in range(0, len(proof), 32)]
        here, j, width = _leaf(index, key, payload), index, count
        while width > 1:
            if j ^ 1 < width:
                if not hashes:
                    return "bad_seal", None
                sibling = hashes.pop(0)
                here = _node(here, sibling) if j % 2 == 0 else _node(sibling, here)
            j, width = j // 2, (width + 1) // 2
        if hashes:
            return "bad_seal", None
        head = attachment[:SEAL_LEN]
        with self._lock:
            memo = self._checked.get(head)
        if memo is not None and memo[0] == here:
            return memo[1]
        _magic, role_no, sender, counter, t = _HEADER.unpack(head[: _HEADER.size])
        public = self.public.get(SIGNING_ROLES[role_no]) if role_no < len(SIGNING_ROLES) else None
        if public is None:
            return "unknown_role", None
        try:
            public.verify(head[_HEADER.size :], head[: _HEADER.size] + b"M" + here)
        except InvalidSignature:
            return "bad_seal", None
        result = (None, SealInfo(SIGNING_ROLES[role_no], sender, counter, t, b""))
        self._remember(head, (here, result))
        return result

    def _remember(self, signature: bytes, entry: tuple) -> None:
        with self._lock:
            self._checked[signature] = entry
            while len(self._checked) > MEMO_ENTRIES:
                self._checked.popitem(last=False)

    def _verify(
        self, key: str, payload: bytes, attachment: bytes, deleted: bool
    ) -> tuple[str | None, SealInfo | None]:
        header = attachment[: _HEADER.size]
        _magic, role_no, sender, counter, t = _HEADER.unpack(header)
        if role_no >= len(SIGNING_ROLES):
            return "unknown_role", None
        role = SIGNING_ROLES[role_no]
        public = self.public.get(role)
        if public is None:
            return "unknown_role", None
        extra = attachment[SEAL_LEN:]
        try:
            public.verify(attachment[_HEADER.size : SEAL_LEN],
                          _message(header, deleted, key, payload, extra))  # fmt: skip
        except InvalidSignature:
            return "bad_seal", None
        return None, SealInfo(role, sender, counter, t, extra)

    def recent(self, t: float) -> bool:
        """``t`` (a seal's time) is within the window of this clock."""
        return abs(self.clock() - t) <= self.window_s


def _leaf(index: int, key: str, payload: bytes) -> bytes:
    return hashlib.sha256(b"".join((b"\0", struct.pack("<H", index), b"P", key.encode(), b"\0",
                                    hashlib.sha256(payload).digest()))).digest()  # fmt: skip


def _node(left: bytes, right: bytes) -> bytes:
    return hashlib.sha256(b"\1" + left + right).digest()


def _message(header: bytes, deleted: bool, key: str, payload: bytes, extra: bytes) -> bytes:
    return b"".join((header, b"D" if deleted else b"P", key.encode(), b"\0",
                     struct.pack("<I", len(extra)), extra,
                     hashlib.sha256(payload).digest()))  # fmt: skip


def extra_of(attachment: bytes | None) -> bytes | None:
    """What follows a seal in an attachment (all of it when there is no seal)."""
    if attachment is not None and len(attachment) >= SEAL_LEN and attachment[:3] == MAGIC:
        return attachment[SEAL_LEN:]
    return attachment


def sender_of(attachment: bytes | None) -> bytes | None:
    """The sender id of a seal (check the seal first: this reads, it does not verify)."""
    if attachment is None or len(attachment) < SEAL_LEN or attachment[:3] not in (
        MAGIC, TREE_MAGIC,
    ):  # fmt: skip
        return None
    return _HEADER.unpack(attachment[: _HEADER.size])[2]


class NewSenders:
    """Tells the first validly sealed sample of a sender never seen before (a restarted
    process, which numbers its frames afresh); bounded, so a flood of senders costs little."""

    def __init__(self, limit: int = 64) -> None:
        self._seen: set[bytes] = set()
        self._limit = limit

    def first(self, attachment: bytes | None) -> bool:
        """Call only for a sample whose seal was checked: this reads it, it does not verify."""
        sender = sender_of(attachment)
        if sender is None or sender in self._seen:
            return False
        if len(self._seen) >= self._limit:
            self._seen.clear()
        self._seen.add(sender)
        return True


class Freshness:
    """One subscription's replay guard: per (sender, key), counters only go up; times stay
    within the window of the receiver's clock."""

    def __init__(self, sealer: Sealer, max_entries: int = 4096) -> None:
        self.sealer = sealer
        self._last: OrderedDict[tuple[bytes, str], int] = OrderedDict()
        self._max = max_entries
        self._lock = threading.Lock()

    def accept(
        self, kind: str, key: str, payload: bytes, attachment: bytes | None, *, deleted: bool
    ) -> str | None:
        """None when the sample is to be taken, else why not (``unsealed``, ``bad_seal``,
        ``wrong_role``, ``unknown_role``, ``stale``, ``replayed``)."""
        problem, info = self.sealer.check(kind, key, payload, attachment, deleted=deleted)
        if problem is not None:
            return problem
        if not self.sealer.recent(info.t):
            return "stale"
        slot = (info.sender, key)
        with self._lock:
            last = self._last.get(slot)
            if last is not None and info.counter <= last:
                return "replayed"
            self._last[slot] = info.counter
            self._last.move_to_end(slot)
            while len(self._last) > self._max:
                self._last.popitem(last=False)
        return None


# ------------------------------------------------------------------------------ key files


def _raw(public: Ed25519PublicKey | None) -> bytes | None:
    return None if public is None else public.public_bytes(Encoding.Raw, PublicFormat.Raw)


def read_key_file(path: str | Path, what: str, *, private: bool) -> str:
    """The text of a key file, refused (BadInput naming ``what``) unless it is a regular file
    of at most 4 KiB and, for a private key, readable by its owner only. Opened without
    blocking, so a FIFO or a device is refused, not read."""
    p = Path(path)
    try:
        fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK | os.O_NOCTTY)
    except OSError as exc:
        raise BadInput(f"{what}: cannot read {p}: {exc.strerror or exc}") from exc
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise BadInput(f"{what}: {p} is not a regular file")
        if st.st_size > MAX_KEY_FILE:
            raise BadInput(f"{what}: {p} is {st.st_size} bytes, a key file is at most "
                           f"{MAX_KEY_FILE}")  # fmt: skip
        if private and st.st_mode & 0o077:
            raise BadInput(f"{what}: {p} is readable by others (mode "
                           f"{stat.S_IMODE(st.st_mode):04o}): chmod 600 {p}")  # fmt: skip
        data = os.read(fd, MAX_KEY_FILE + 1)
    finally:
        os.close(fd)
    try:
        return data.decode("ascii")
    except UnicodeDecodeError:
        raise BadInput(f"{what}: {p} is not a cellfleet key file (not text)") from None


def _hex_key(text: str, what: str) -> bytes:
    if not _HEX64.fullmatch(text):
        raise BadInput(f"{what}: not a key (64 hex digits expected)")
    raw = bytes.fromhex(text)
    if len(set(raw)) <= 1:
        raise BadInput(f"{what}: a degenerate key (every byte the same)")
    return raw


def load_private_key(path: str | Path, role: str) -> Ed25519PrivateKey:
    """Role ``role``'s signing key: a file of one line, 64 hex digits (the Ed25519 seed)."""
    what = f"security.private_keys: {role}"
    lines = [ln.strip() for ln in read_key_file(path, what, private=True).splitlines()]
    body = [ln for ln in lines if ln and not ln.startswith("#")]
    if len(body) != 1:
        raise BadInput(f"{what}: {path} must hold one key line, it holds {len(body)}")
    return Ed25519PrivateKey.from_private_bytes(_hex_key(body[0], f"{what} ({path})"))


def load_public_keys(path: str | Path) -> dict[str, Ed25519PublicKey]:
    """The site's public keys: ``role = "<64 hex digits>"`` lines (comments with ``#``)."""
    what = "keys"
    text = read_key_file(path, what, private=False)
    keys: dict[str, Ed25519PublicKey] = {}
    for n, raw_line in enumerate(text.splitlines(), 1):
        line = raw_line.split("#", 1)[0].strip()
        if not line:
            continue
        role, eq, value = (part.strip() for part in line.partition("="))
        where = f"{what}: {path}:{n}"
        if not eq or role not in SIGNING_ROLES:
            raise BadInput(f"{where}: expected `<role> = \"<hex>\"` with a role of "
                           f"{', '.join(SIGNING_ROLES)}")  # fmt: skip
        if role in keys:
            raise BadInput(f"{where}: {role} is listed twice")
        raw = _hex_key(value.strip('"'), f"{where} ({role})")
        if raw in _DEGENERATE:
            raise BadInput(f"{where} ({role}): a degenerate public key")
        keys[role] = Ed25519PublicKey.from_public_bytes(raw)
    if not keys:
        raise BadInput(f"{what}: {path} lists no role's key")
    return keys


def new_site_keys(folder: str | Path, roles: Iterable[str] = SIGNING_ROLES) -> Path:
    """Writes ``<role>.key`` (mode 0600) for each role and the public-key file; returns the
    latter's path. Never overwrites a key."""
    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    roles = list(roles)
    taken = [out / f"{r}.key" for r in roles if (out / f"{r}.key").exists()]
    if taken or (out / PUBLIC_KEYS_FILE).exists():
        raise BadInput(f"keys new: {taken[0] if taken else out / PUBLIC_KEYS_FILE} exists "
                       "(a site's keys are never overwritten: choose an empty folder)")  # fmt: skip
    lines = ["# cellfleet public keys, one per role: give this file to every host and operator"]
    for role in roles:
        private = Ed25519PrivateKey.generate()
        seed = private.private_bytes_raw().hex()
        write_private(out / f"{role}.key", f"# cellfleet {role} signing key: keep it 0600\n"
                                            f"{seed}\n")  # fmt: skip
        lines.append(f'{role} = "{_raw(private.public_key()).hex()}"')
    write_private(out / PUBLIC_KEYS_FILE, "\n".join(lines) + "\n")
    return out / PUBLIC_KEYS_FILE


def public_keys_text(sealer: Sealer) -> str:
    """The public-key file of ``sealer``'s roles (the demo writes it for its clients)."""
    lines = ["# cellfleet public keys, one per role (this demo's own, new each run)"]
    lines += [f'{role} = "{_raw(key).hex()}"' for role, key in sealer.public.items()]
    return "\n".join(lines) + "\n"


def write_private(path: Path, text: str) -> None:
    """Creates ``path`` readable by its owner only (0600 from the first byte)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(text)


def site_sealer(
    public_keys: str | Path,
    private_keys: str | Path | None,
    roles: Iterable[str],
    *,
    window_s: float = DEFAULT_WINDOW_S,
) -> Sealer:
    """The sealer of a process running ``roles``: the site's public keys, and from the
    folder ``private_keys`` the signing key of each of those roles that signs."""
    public = load_public_keys(public_keys)
    signing = {}
    for role in roles:
        if role not in SIGNING_ROLES:
            continue
        if private_keys is None:
            raise BadInput(f"security.private_keys: {role} signs its messages: name the "
                           "folder of its key (cellfleet keys new DIR)")  # fmt: skip
        signing[role] = load_private_key(Path(private_keys) / f"{role}.key", role)
        if role not in public:
            raise BadInput(f"keys: {public_keys} has no key for {role}")
    return Sealer(public, signing, window_s=window_s)
