"""Signing benchmark: Ed25519 sign + verify of CooperativeFeature messages (security/).

Times, for payloads of 48 KiB (compact wire map), 200 KB (the issue's target: < 1 ms for sign +
verify) and 1.5 MB (paper-size dense map): the payload digest (SHA-256), building the canonical
signed bytes, ``Signer.sign`` (digest + Ed25519 signature) and ``Verifier.verify`` (digest +
allowlist lookup + Ed25519 verification + replay/stale checks), on plain-Python messages (what
the nodes pass is an rclpy message with the same fields). Medians over ``--repeats`` runs.

    PYTHONPATH=. .venv/bin/python bench/bench_signing.py
    PYTHONPATH=. .venv/bin/python bench/bench_signing.py --repeats 2000 --sizes 200000
"""

from __future__ import annotations

import argparse
import array
import hashlib
import platform
import statistics
import time
from types import SimpleNamespace as NS

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from v2x_ahd_ros.features import GRID_KEYS
from v2x_ahd_ros.security.canonical import signed_bytes
from v2x_ahd_ros.security.keys import TrustStore
from v2x_ahd_ros.security.verify import Signer, Verifier


def feature_msg(nbytes: int, seq: int, stamp_ns: int) -> NS:
    rng = np.random.default_rng(0)
    grid = NS(**{k: (2 if k == "stride" else 0.4) for k in GRID_KEYS})
    pose = NS(position=NS(x=10.0, y=-3.0, z=1.8), orientation=NS(x=0.0, y=0.0, z=0.0, w=1.0))
    return NS(header=NS(stamp=NS(sec=stamp_ns // 10**9, nanosec=stamp_ns % 10**9),
                        frame_id="cav_1/lidar"),
              agent_id="cav_1", agent_type=0, sensor_pose=pose, world_frame_id="map",
              sensor_height=1.8, grid=grid, shape=array.array("I", [nbytes // 2, 1, 1]), dtype=1,
              encoding=0, payload=array.array("B", rng.bytes(nbytes)), sequence=seq,
              model_id="1c153b19d6d6", auth_scheme="", auth_tag=array.array("B"))


def median_ms(fn, repeats: int) -> float:
    times = []
    for i in range(repeats):
        t0 = time.perf_counter()
        fn(i)
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def bench_size(n: int, signer: Signer, trust: TrustStore, repeats: int) -> tuple[float, ...]:
    """Median ms of sha256, canonical bytes, sign, verify, and sign + verify for n bytes."""
    msg = feature_msg(n, 1, 10**18)
    payload = bytes(msg.payload)
    sha = median_ms(lambda _i: hashlib.sha256(payload).digest(), repeats)
    canon = median_ms(lambda _i: signed_bytes(msg), repeats)
    sign = median_ms(lambda _i: signer.sign(msg), repeats)
    verifier = Verifier(trust, window_s=1e9)
    verify_ms: list[float] = []

    def sign_verify(i: int) -> None:
        msg.sequence = i + 1             # each a new sequence number: no replay refusal
        signer.sign(msg)
        t0 = time.perf_counter()
        verifier.verify(msg, 0)
        verify_ms.append((time.perf_counter() - t0) * 1e3)

    both = median_ms(sign_verify, repeats)
    return sha, canon, sign, statistics.median(verify_ms), both


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=500)
    ap.add_argument("--sizes", default="49152,200000,1572864", help="payload bytes, comma list")
    args = ap.parse_args()
    key = Ed25519PrivateKey.generate()
    signer = Signer(key, "cav_1")
    trust = TrustStore()
    trust.add("cav_1", 0, key.public_key())
    print(f"# {platform.processor() or platform.machine()}, Python {platform.python_version()}, "
          f"median of {args.repeats} runs, ms")
    print(f"{'payload':>10} {'sha256':>8} {'canon':>8} {'sign':>8} {'verify':>8} {'sign+ver':>9}")
    for n in (int(s) for s in args.sizes.split(",")):
        sha, canon, sign, ver, both = bench_size(n, signer, trust, args.repeats)
        print(f"{n:>10} {sha:8.3f} {canon:8.3f} {sign:8.3f} {ver:8.3f} {both:9.3f}")


if __name__ == "__main__":
    main()
