"""The line protocol's parser and encoder: arbitrary bytes never crash it, and what is encoded reads back exactly."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from xray6d.hardware import protocol as P

printable = st.text(alphabet=st.characters(min_codepoint=0x20, max_codepoint=0x7E), max_size=40)
numbers = st.floats(allow_nan=False, allow_infinity=False, width=64)
mnemonic = st.from_regex(r"[A-Z][A-Z0-9]{0,7}", fullmatch=True)
headers = st.builds(lambda star, parts: ("*" if star else "") + ":".join(parts),
                    st.booleans(), st.lists(mnemonic, min_size=1, max_size=3))


@settings(max_examples=400)
@given(st.binary(max_size=200))
def test_arbitrary_bytes_parse_or_raise_protocol_error(data):
    for parse in (P.parse_command, P.parse_reply):
        try:
            parse(data)
        except P.ProtocolError as exc:
            assert exc.code < 0
        # Anything else (IndexError, UnicodeDecodeError, ...) fails the test.


@given(headers, st.booleans(), st.lists(st.one_of(numbers, printable), max_size=6))
def test_command_round_trip(header, query, args):
    line = P.encode_command(header + ("?" if query else ""), *args)
    assert line.endswith(b"\n") and line.count(b"\n") == 1
    cmd = P.parse_command(line)
    assert cmd.header == header and cmd.query == query
    assert len(cmd.args) == len(args)
    for got, want in zip(cmd.args, args):
        if isinstance(want, str):
            assert got == want
        else:
            assert got == want and math.copysign(1, got) == math.copysign(1, want)  # exact, sign of zero too


@given(st.lists(st.one_of(numbers, printable), min_size=1, max_size=6))
def test_value_reply_round_trip(values):
    r = P.parse_reply(P.encode_values(*values))
    assert r.error is None
    assert list(r.values) == [v if isinstance(v, str) else float(v) for v in values]


@given(st.integers(-999, 0), printable)
def test_error_reply_round_trip(code, message):
    r = P.parse_reply(P.encode_error(code, message))
    assert r.error == (code, message.replace('"', "'"))


def test_block_layout():
    assert P.encode_block(b"abc") == b"#13abc\n"
    assert P.encode_block(b"x" * 12345)[:7] == b"#512345"


@pytest.mark.parametrize("line, code", [
    (b"CARM:MOVE 1,,2\n", P.MISSING_PARAMETER),
    (b"CARM:MOVE 1 2\n", P.SYNTAX_ERROR),
    (b'SIM:PLACE "open\n', P.SYNTAX_ERROR),
    (b"CARM:MOVE\x01 1\n", P.SYNTAX_ERROR),
    (b"1CARM\n", P.COMMAND_ERROR),
    (b"CARM:MOVE 1e999\n", None),  # parses to inf: the device's range check refuses it
    (b"X" * (P.MAX_LINE + 1), P.INPUT_BUFFER_OVERRUN),
])
def test_malformed_commands_name_their_scpi_code(line, code):
    if code is None:
        assert P.parse_command(line).args == (math.inf,)
        return
    with pytest.raises(P.ProtocolError) as e:
        P.parse_command(line)
    assert e.value.code == code


def test_non_finite_numbers_are_never_sent():
    with pytest.raises(ValueError, match="non-finite"):
        P.encode_command("CARM:MOVE", math.nan)
