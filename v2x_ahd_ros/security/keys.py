"""Ed25519 keys of the agents: a key directory and a trust file (allowlist), no ROS.

Key directory (``v2x-ahd-keys --dir DIR``; created 0700)::

    DIR/<agent>.key     private key, PEM PKCS#8, mode 0600 (looser modes are refused)
    DIR/<agent>.pub     public key: one line "ed25519 <64 hex> <agent> <type>"
    DIR/trust.yaml      the allowlist the fusion node loads (public keys only)

Trust file (``format: v2x_ahd_trust/1``)::

    agents:
      cav_0: {type: vehicle, keys: ["ed25519:<64 hex>"]}
      rsu_0: {type: infrastructure, keys: ["ed25519:<64 hex>", ...]}   # rotation: several keys
    revoked: ["<key id>", ...]      # key ids (16 hex) refused even when listed above

A key id is the first 16 hex digits of SHA-256 of the raw 32-byte public key; it travels in
front of every signature so a receiver picks the key without trying them all. Private key bytes
are never part of an error message, a log line or ``repr``.
"""

from __future__ import annotations

import hashlib
import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from cryptography.hazmat.primitives import serialization
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey, Ed25519PublicKey

__all__ = [
    "AGENT_TYPES", "KeyFileError", "TRUST_FORMAT", "TrustStore", "TrustedAgent", "ensure_keys",
    "generate_key",
    "key_id", "load_private_key", "private_key_path", "public_raw", "revoke", "trust_path",
]

TRUST_FORMAT = "v2x_ahd_trust/1"
AGENT_TYPES = {"vehicle": 0, "infrastructure": 1}
_TYPE_NAMES = {v: k for k, v in AGENT_TYPES.items()}
_AGENT = re.compile(r"^[A-Za-z][A-Za-z0-9_]*$")
_HEX64 = re.compile(r"^[0-9a-f]{64}$")


class KeyFileError(ValueError):
    """A key or trust file is missing, malformed or too widely accessible."""


def _check_agent(agent: str) -> str:
    if not _AGENT.match(agent or ""):
        raise KeyFileError(f"agent name {agent!r} is not a ROS name segment "
                           "([A-Za-z][A-Za-z0-9_]*)")
    return agent


def agent_type_code(value: Any) -> int:
    """``vehicle``/``infrastructure`` or 0/1 -> 0/1."""
    if isinstance(value, str) and value in AGENT_TYPES:
        return AGENT_TYPES[value]
    if isinstance(value, int) and not isinstance(value, bool) and value in _TYPE_NAMES:
        return value
    raise KeyFileError(f"agent type {value!r} is not one of {sorted(AGENT_TYPES)} (or 0/1)")


def public_raw(key: Ed25519PrivateKey | Ed25519PublicKey) -> bytes:
    pub = key.public_key() if isinstance(key, Ed25519PrivateKey) else key
    return pub.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def key_id(key: bytes | Ed25519PrivateKey | Ed25519PublicKey) -> str:
    raw = key if isinstance(key, bytes) else public_raw(key)
    return hashlib.sha256(raw).hexdigest()[:16]


def private_key_path(keydir: str | Path, agent: str) -> Path:
    return Path(keydir) / f"{_check_agent(agent)}.key"


def trust_path(keydir: str | Path) -> Path:
    return Path(keydir) / "trust.yaml"


def _check_private_mode(path: Path) -> None:
    st = path.stat()
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"{path}: not a regular file")
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o077:
        raise KeyFileError(f"{path}: permissions {mode:04o} are too open for a private key "
                           f"(group/others may read it); run: chmod 600 {path}")


def load_private_key(path: str | Path) -> Ed25519PrivateKey:
    """Read a PEM PKCS#8 Ed25519 private key; refuses files readable by group or others."""
    path = Path(path)
    if not path.is_file():
        raise KeyFileError(f"private key not found: {path}")
    _check_private_mode(path)
    try:
        key = serialization.load_pem_private_key(path.read_bytes(), password=None)
    except (ValueError, TypeError) as exc:
        # The exception text of the parser never contains key material, only its kind.
        raise KeyFileError(f"{path}: not an unencrypted PEM PKCS#8 private key "
                           f"({type(exc).__name__})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise KeyFileError(f"{path}: not an Ed25519 key ({type(key).__name__})")
    return key


def _write_private(path: Path, key: Ed25519PrivateKey) -> None:
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                            serialization.NoEncryption())
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    # O_EXCL + mode 0600 at creation: the key is never readable by others, not even briefly.
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.write(fd, pem)
        os.fsync(fd)
    finally:
        os.close(fd)
    os.chmod(tmp, 0o600)              # umask may have removed bits, never added: be explicit
    tmp.replace(path)


@dataclass
class TrustedAgent:
    agent_type: int
    keys: dict[str, Ed25519PublicKey] = field(default_factory=dict)    # key id -> key


@dataclass
class TrustStore:
    """Allowlist: agent -> type and public keys; revoked key ids."""

    agents: dict[str, TrustedAgent] = field(default_factory=dict)
    revoked: set[str] = field(default_factory=set)
    source: str = ""

    @classmethod
    def load(cls, path: str | Path) -> TrustStore:
        path = Path(path)
        if not path.is_file():
            raise KeyFileError(f"trust file not found: {path}")
        mode = stat.S_IMODE(path.stat().st_mode)
        if mode & 0o022:
            raise KeyFileError(f"{path}: permissions {mode:04o} let group/others rewrite the "
                               f"allowlist; run: chmod 644 {path}")
        try:
            doc = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as exc:
            raise KeyFileError(f"{path}: not valid YAML: {exc}") from None
        return cls.from_dict(doc, str(path))

    @classmethod
    def from_dict(cls, doc: Any, source: str = "") -> TrustStore:
        where = source or "trust file"
        if not isinstance(doc, dict) or doc.get("format") != TRUST_FORMAT:
            got = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
            raise KeyFileError(f"{where}: format must be {TRUST_FORMAT!r}, got {got!r}")
        store = cls(source=source)
        agents = doc.get("agents") or {}
        if not isinstance(agents, dict):
            raise KeyFileError(f"{where}: 'agents' must be a mapping agent -> {{type, keys}}")
        for name, entry in agents.items():
            _check_agent(str(name))
            if not isinstance(entry, dict):
                raise KeyFileError(f"{where}: agent {name!r} must map to {{type, keys}}")
            ta = TrustedAgent(agent_type_code(entry.get("type", "vehicle")))
            for text in entry.get("keys") or []:
                raw = _parse_public(str(text), f"{where}: agent {name!r}")
                ta.keys[key_id(raw)] = Ed25519PublicKey.from_public_bytes(raw)
            store.agents[str(name)] = ta
        revoked = doc.get("revoked") or []
        if not isinstance(revoked, list):
            raise KeyFileError(f"{where}: 'revoked' must be a list of key ids")
        store.revoked = {str(r).lower() for r in revoked}
        return store

    def to_dict(self) -> dict[str, Any]:
        return {"format": TRUST_FORMAT,
                "agents": {a: {"type": _TYPE_NAMES[t.agent_type],
                               "keys": [f"ed25519:{public_raw(k).hex()}" for k in t.keys.values()]}
                           for a, t in sorted(self.agents.items())},
                "revoked": sorted(self.revoked)}

    def save(self, path: str | Path) -> None:
        path = Path(path)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        tmp.write_text("# v2x_ahd_ros allowlist (public keys only); see v2x-ahd-keys --help\n"
                       + yaml.safe_dump(self.to_dict(), sort_keys=False))
        os.chmod(tmp, 0o644)
        tmp.replace(path)

    def add(self, agent: str, agent_type: int, pub: Ed25519PublicKey) -> str:
        ta = self.agents.setdefault(_check_agent(agent), TrustedAgent(agent_type))
        if ta.agent_type != agent_type:
            raise KeyFileError(f"agent {agent!r} is listed as {_TYPE_NAMES[ta.agent_type]}, "
                               f"not {_TYPE_NAMES[agent_type]}")
        kid = key_id(pub)
        ta.keys[kid] = pub
        return kid

    def key_for(self, kid: str) -> str | None:
        """The agent a key id belongs to, or None."""
        return next((a for a, t in self.agents.items() if kid in t.keys), None)


def _parse_public(text: str, where: str) -> bytes:
    body = text.split(":", 1)[1] if text.startswith("ed25519:") else text
    body = body.strip().lower()
    if not _HEX64.match(body):
        raise KeyFileError(f"{where}: public key {text[:20]!r}... is not 'ed25519:<64 hex>'")
    return bytes.fromhex(body)


def read_public_file(path: str | Path) -> tuple[str, int, Ed25519PublicKey]:
    """``<agent>.pub`` -> (agent, type, key)."""
    parts = Path(path).read_text().split()
    if len(parts) != 4 or parts[0] != "ed25519":
        raise KeyFileError(f"{path}: expected 'ed25519 <64 hex> <agent> <type>'")
    raw = _parse_public(parts[1], str(path))
    pub = Ed25519PublicKey.from_public_bytes(raw)
    return _check_agent(parts[2]), agent_type_code(parts[3]), pub


def _ensure_dir(keydir: Path) -> None:
    keydir.mkdir(parents=True, exist_ok=True, mode=0o700)
    mode = stat.S_IMODE(keydir.stat().st_mode)
    if mode & 0o077:
        os.chmod(keydir, 0o700)


def load_trust_or_empty(keydir: Path) -> TrustStore:
    p = trust_path(keydir)
    return TrustStore.load(p) if p.exists() else TrustStore(source=str(p))


def generate_key(keydir: str | Path, agent: str, agent_type: Any = "vehicle",
                 force: bool = False) -> str:
    """New key pair for ``agent`` in ``keydir`` (private 0600, .pub, added to trust.yaml).

    Returns the key id. An existing private key is kept unless ``force`` (the old public key
    stays in trust.yaml until revoked, so receivers can rotate without a gap).
    """
    keydir = Path(keydir)
    code = agent_type_code(agent_type)
    _ensure_dir(keydir)
    path = private_key_path(keydir, agent)
    if path.exists() and not force:
        raise KeyFileError(f"{path} exists (use --force to replace it; the old public key stays "
                           f"trusted until revoked)")
    if path.exists():
        path.unlink()
    key = Ed25519PrivateKey.generate()
    _write_private(path, key)
    (keydir / f"{agent}.pub").write_text(
        f"ed25519 {public_raw(key).hex()} {agent} {_TYPE_NAMES[code]}\n")
    store = load_trust_or_empty(keydir)
    kid = store.add(agent, code, key.public_key())
    store.save(trust_path(keydir))
    return kid


def revoke(keydir: str | Path, target: str) -> list[str]:
    """Revoke a key id, or every key of an agent; returns the revoked ids (trust.yaml updated)."""
    keydir = Path(keydir)
    store = load_trust_or_empty(keydir)
    if target in store.agents:
        ids = sorted(store.agents[target].keys)
    elif store.key_for(target.lower()) is not None:
        ids = [target.lower()]
    else:
        raise KeyFileError(f"{target!r} is neither an agent nor a key id in {store.source}")
    store.revoked.update(ids)
    store.save(trust_path(keydir))
    return ids


def ensure_keys(keydir: str | Path, agents: Any) -> dict[str, Path]:
    """A key for every ``(name, agent_type)`` of ``agents`` (generated where missing, existing
    ones kept and re-listed in trust.yaml); returns agent -> private key path. The launcher and
    the demo call this so a run is signed without any manual step."""
    import fcntl

    keydir = Path(keydir)
    _ensure_dir(keydir)
    out: dict[str, Path] = {}
    # One writer at a time: launchers started together must not lose each other's agents.
    with open(keydir / ".lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        for name, agent_type in agents:
            path = private_key_path(keydir, name)
            if not path.exists():
                generate_key(keydir, name, agent_type)
            else:
                store = load_trust_or_empty(keydir)
                key = load_private_key(path)          # also checks the file's permissions
                if key_id(key) not in store.agents.get(name, TrustedAgent(0)).keys:
                    store.add(name, agent_type_code(agent_type), key.public_key())
                    store.save(trust_path(keydir))
            out[name] = path
    return out
