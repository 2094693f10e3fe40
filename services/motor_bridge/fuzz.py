"""Random and corrupted byte streams for the parsers (the tests and ``bench/bench_serial.py``).

A stream is a run of segments ``garbage, good_a, good_b``: garbage is random bytes or a valid
frame damaged (a byte changed, inserted or deleted, a frame cut short, two frames spliced),
never with its delimiter, so it runs into ``good_a``; ``good_b`` must always get through
(resynchronisation within one frame). Every good frame carries a value no garbage frame can
carry, so an accepted corrupted frame is caught.
"""

from __future__ import annotations

import random
from dataclasses import dataclass

from wmr import protocol as p

GOOD_LIMIT = 8.0  #: good set-points are within +-GOOD_LIMIT; damaged ones come from outside it


@dataclass
class Stream:
    data: bytes
    good: list[p.SetSpeed]  #: every intact message, in order
    must_arrive: list[int]  #: indices into ``good`` that must be accepted (the good_b of each segment)
    segment_ends: list[int]  #: byte offset after each segment's good_b
    garbage_bytes: int
    damaged_frames: int


def _damaged(rng: random.Random, seq: int) -> bytes:
    kind = rng.randrange(6)
    if kind == 0:
        return bytes(rng.getrandbits(8) for _ in range(rng.randrange(1, 300)))
    v = rng.uniform(GOOD_LIMIT + 1.0, 1e6) * rng.choice((-1.0, 1.0))
    msg: p.Msg = rng.choice((p.SetSpeed(v, -v), p.Feedback(t_us=rng.getrandbits(32), speed_right=v),
                             p.SetGains(v, v, 0.0, v, v)))  # fmt: skip
    f = bytearray(p.encode(msg, seq)[:-1])
    at = rng.randrange(len(f))
    if kind == 1:
        f[at] = (f[at] + rng.randrange(1, 255)) % 256 or 1  # any other non-zero value
    elif kind == 2:
        f.insert(at, rng.getrandbits(8))
    elif kind == 3:
        del f[at]
    elif kind == 4:
        f = f[:at]
    else:
        other = p.encode(p.SetSpeed(-v, v), seq + 1)[:-1]
        f = f[:at] + other[rng.randrange(len(other)) :]
    return bytes(f)


def stream(seed: int, n_bytes: int) -> Stream:
    rng = random.Random(seed)
    out = bytearray()
    good: list[p.SetSpeed] = []
    must: list[int] = []
    ends: list[int] = []
    garbage = damaged = 0
    seq = 0
    while len(out) < n_bytes:
        g = _damaged(rng, seq)
        damaged += 1
        garbage += len(g)
        out += g
        for _ in range(2):
            seq = (seq + 1) & 0xFF
            v = round(rng.uniform(-GOOD_LIMIT, GOOD_LIMIT), 3)
            # left: unique over any 65536 consecutive good frames (and exact in binary32)
            msg = p.SetSpeed(p.f32(v), -(len(good) % 65536) / 8192.0)
            good.append(msg)
            out += p.encode(msg, seq)
        must.append(len(good) - 1)
        ends.append(len(out))
        seq = (seq + 1) & 0xFF
    return Stream(bytes(out), good, must, ends, garbage, damaged)
