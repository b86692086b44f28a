"""Fuzzing the decoder: hostile bytes end in a ProtocolError and nothing else, ever."""

from __future__ import annotations

import collections

import msgpack
import numpy as np

from protocol.codec import decode, encode
from protocol.errors import DecodeError, ProtocolError, SchemaError, ValidationError
from protocol.fuzzing import fuzz_inputs, mutate_bytes, mutate_structure, seed_corpus

N_INPUTS = 12_000


def test_decode_raises_only_protocol_errors_on_hostile_input():
    rng = np.random.default_rng(424242)
    corpus = seed_corpus(rng)
    outcomes: collections.Counter[str] = collections.Counter()
    for i, data in enumerate(fuzz_inputs(rng, N_INPUTS, corpus)):
        try:
            msg = decode(data)
        except ProtocolError as err:
            # The decoder's last-resort wrapper would hide a bug behind a ProtocolError.
            assert "internal decoder error" not in err.problem, (i, data[:64], err)
            assert err.field and len(str(err)) < 400
            outcomes[type(err).__name__] += 1
        else:  # some mutations keep a message valid; then it must survive another round trip
            assert decode(encode(msg)) == msg
            outcomes["valid"] += 1
    assert sum(outcomes.values()) == N_INPUTS
    # The fuzzer reaches every stage of the decoder, not just the msgpack parser.
    for stage in (DecodeError, SchemaError, ValidationError):
        assert outcomes[stage.__name__] > N_INPUTS // 100, outcomes
    assert outcomes["valid"] > 0


def test_fuzz_inputs_are_reproducible_from_the_seed():
    a = list(fuzz_inputs(np.random.default_rng(7), 300))
    b = list(fuzz_inputs(np.random.default_rng(7), 300))
    assert a == b and len(set(a)) > 250


def test_mutations_change_valid_encodings(rng):
    corpus = seed_corpus(rng, per_kind=1)
    for wire in corpus:
        assert decode(wire) is not None
        changed = sum(mutate_bytes(wire, rng, corpus) != wire for _ in range(50))
        assert changed >= 45
        structural = [msgpack.unpackb(mutate_structure(wire, rng), raw=False) for _ in range(50)]
        assert sum(s != msgpack.unpackb(wire, raw=False) for s in structural) >= 25
