"""v2x-ahd-keys: manage the agents' Ed25519 keys (generate | list | revoke | export-public).

Key directory layout (``--dir``, default ``keys/``; see :mod:`v2x_ahd_ros.security.keys`)::

    <agent>.key  private key (PEM PKCS#8, 0600)    <agent>.pub  public key
    trust.yaml   allowlist for the fusion nodes (public keys, agent types, revoked key ids)

Examples::

    v2x-ahd-keys --dir keys generate cav_0 cav_1 rsu_0:infrastructure
    v2x-ahd-keys --dir keys list
    v2x-ahd-keys --dir keys revoke cav_1            # every key of cav_1 (or a key id)
    v2x-ahd-keys --dir keys export-public -o trust.yaml cav_0 rsu_0

Private key bytes are never printed; ``list`` checks each private key's permissions (0600).
Exit codes: 0 ok, 2 usage or key error.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from v2x_ahd_ros.security.keys import (
    KeyFileError,
    TrustStore,
    generate_key,
    key_id,
    load_private_key,
    load_trust_or_empty,
    private_key_path,
    revoke,
    trust_path,
)

__all__ = ["build_parser", "main"]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="v2x-ahd-keys", description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--dir", default="keys", help="key directory (default: keys)")
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="new key pair per agent, added to trust.yaml")
    g.add_argument("agents", nargs="+", help="AGENT or AGENT:TYPE (vehicle | infrastructure; "
                                             "default: rsu_* infrastructure, others vehicle)")
    g.add_argument("--force", action="store_true", help="replace existing private keys")
    sub.add_parser("list", help="agents, key ids, revocations, private key permissions")
    r = sub.add_parser("revoke", help="revoke a key id or every key of an agent")
    r.add_argument("targets", nargs="+")
    e = sub.add_parser("export-public", help="write an allowlist (public keys only)")
    e.add_argument("agents", nargs="*", help="agents to include (default: all)")
    e.add_argument("-o", "--out", default="-", help="output file (default: stdout)")
    return p


def _split(spec: str) -> tuple[str, str]:
    name, _, typ = spec.partition(":")
    return name, typ or ("infrastructure" if name.startswith("rsu") else "vehicle")


def _list(keydir: Path) -> None:
    store = load_trust_or_empty(keydir)
    print(f"trust file {trust_path(keydir)}: {len(store.agents)} agents, "
          f"{len(store.revoked)} revoked key ids")
    for agent, ta in sorted(store.agents.items()):
        typ = "infrastructure" if ta.agent_type else "vehicle"
        priv = private_key_path(keydir, agent)
        local = "no private key here"
        if priv.exists():
            try:
                local = f"private key {priv.name} ok (0600, id {key_id(load_private_key(priv))})"
            except KeyFileError as exc:
                local = f"PRIVATE KEY REFUSED: {exc}"
        for kid in sorted(ta.keys):
            state = "REVOKED" if kid in store.revoked else "trusted"
            print(f"  {agent:<12} {typ:<15} {kid}  {state}")
        print(f"  {agent:<12} {local}")


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    keydir = Path(args.dir)
    try:
        if args.cmd == "generate":
            for spec in args.agents:
                agent, typ = _split(spec)
                kid = generate_key(keydir, agent, typ, force=args.force)
                print(f"{agent}: generated key {kid} ({typ}) -> "
                      f"{private_key_path(keydir, agent)} (0600)")
            print(f"allowlist: {trust_path(keydir)}")
        elif args.cmd == "list":
            _list(keydir)
        elif args.cmd == "revoke":
            for t in args.targets:
                for kid in revoke(keydir, t):
                    print(f"revoked {kid}")
        else:
            store = load_trust_or_empty(keydir)
            missing = [a for a in args.agents if a not in store.agents]
            if missing:
                raise KeyFileError(f"not in {store.source}: {', '.join(missing)}")
            keep = set(args.agents) or set(store.agents)
            out = TrustStore({a: t for a, t in store.agents.items() if a in keep},
                             set(store.revoked))
            if args.out == "-":
                import yaml

                sys.stdout.write(yaml.safe_dump(out.to_dict(), sort_keys=False))
            else:
                out.save(args.out)
                print(f"wrote {args.out}: {len(out.agents)} agents")
    except KeyFileError as exc:
        print(f"v2x-ahd-keys: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
