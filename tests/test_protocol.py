"""Protocol v1 framing: round trips (property-based) and every rejection reason."""

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from snnctl import protocol as pr
from snnctl.hardware.emulator import CORRUPTIONS, corrupt_line

seq = st.integers(0, pr.SEQ_MODULO - 1)
small = st.integers(-pr.MAX_ABS_FIELD, pr.MAX_ABS_FIELD)
text = st.text(alphabet=st.characters(min_codepoint=32, max_codepoint=126,
                                      blacklist_characters=",*$"), min_size=0, max_size=20)

to_plate = st.one_of(st.just(pr.Hello()), st.just(pr.Level()),
                     st.builds(pr.Cmd, seq, small, small))
to_host = st.one_of(
    st.builds(pr.HelloReply, st.integers(1, 99), text),
    st.builds(pr.Pos, seq, st.integers(0, pr.T_US_MODULO - 1), st.integers(-10**6, 10**6),
              st.integers(-10**6, 10**6), st.integers(0, 1)),
    st.builds(pr.Err, st.integers(-999, 999), text))


@settings(max_examples=300, deadline=None)
@given(to_plate)
def test_round_trip_host_to_plate(msg):
    line = pr.encode(msg)
    assert line.startswith(b"$") and line.endswith(b"\n") and len(line) <= pr.MAX_LINE_BYTES
    assert pr.parse_line(line, pr.TO_PLATE) == msg
    # CRLF is accepted too.
    assert pr.parse_line(line[:-1] + b"\r\n", pr.TO_PLATE) == msg


@settings(max_examples=300, deadline=None)
@given(to_host)
def test_round_trip_plate_to_host(msg):
    line = pr.encode(msg)
    assert pr.parse_line(line, pr.TO_HOST) == msg


@settings(max_examples=200, deadline=None)
@given(st.lists(st.builds(pr.Pos, seq, st.integers(0, pr.T_US_MODULO - 1), small, small,
                          st.integers(0, 1)), min_size=1, max_size=8),
       st.integers(1, 17))
def test_splitter_reassembles_any_chunking(msgs, chunk):
    """Lines arriving in arbitrary pieces come out whole, in order."""
    stream = b"".join(pr.encode(m) for m in msgs)
    splitter = pr.LineSplitter()
    out = []
    for i in range(0, len(stream), chunk):
        out += list(splitter.feed(stream[i:i + chunk]))
    assert [pr.parse_line(line, pr.TO_HOST) for line in out] == msgs


def test_known_checksum():
    # NMEA-style XOR: 'C'^'M'^'D'^','^'1'^','^'0'^','^'0'
    body = b"CMD,1,0,0"
    c = 0
    for b in body:
        c ^= b
    assert pr.encode_cmd(1, 0, 0) == b"$CMD,1,0,0*%02X\n" % c
    assert pr.encode_cmd(65536 + 7, -5, 5) == pr.encode(pr.Cmd(7, -5, 5))  # seq wraps


def _reason(line, direction=pr.TO_HOST):
    with pytest.raises(pr.ParseError) as err:
        pr.parse_line(line, direction)
    msg, reason = pr.try_parse(line, direction)
    assert msg is None and reason is err.value.reason
    return err.value.reason


def test_every_rejection_reason():
    good = pr.encode_pos(3, 1000, -12, 34, 1)
    assert _reason(b"$" + b"0" * 80 + b"*00\n") is pr.Reject.TOO_LONG
    assert _reason(good[1:]) is pr.Reject.NO_DOLLAR
    assert _reason(b"\n") is pr.Reject.NO_DOLLAR
    assert _reason(good.replace(b"-12", b"-13")) is pr.Reject.BAD_CHECKSUM
    assert _reason(b"$POS,3,1000,-12,34,1\n") is pr.Reject.BAD_CHECKSUM  # no trailer
    # Lower-case hex digits are not accepted (the spec says upper case).
    lower_line = pr.frame(b"POS,3,1000,-12,34,0")
    assert lower_line[-3:-1].upper() == lower_line[-3:-1]
    hh = lower_line[-3:-1]
    if hh != hh.lower():
        assert _reason(lower_line[:-3] + hh.lower() + b"\n") is pr.Reject.BAD_CHECKSUM
    assert _reason(pr.frame(b"FOO,1")) is pr.Reject.UNKNOWN_TYPE
    # A host->plate type arriving at the host is unknown there (and vice versa).
    assert _reason(pr.encode_cmd(1, 2, 3)) is pr.Reject.UNKNOWN_TYPE
    assert _reason(good, pr.TO_PLATE) is pr.Reject.UNKNOWN_TYPE
    assert _reason(pr.frame(b"POS,3,1000,-12,34")) is pr.Reject.FIELD_COUNT
    assert _reason(pr.frame(b"CMD,1,2"), pr.TO_PLATE) is pr.Reject.FIELD_COUNT
    assert _reason(pr.frame(b"HELLO,1"), pr.TO_PLATE) is pr.Reject.FIELD_COUNT
    for bad in (b"1.5", b"+4", b" 4", b"1_0", b"", b"0x1f"):
        assert _reason(pr.frame(b"POS,3,1000," + bad + b",34,1")) is pr.Reject.NOT_INTEGER
    assert _reason(pr.frame(b"POS,65536,1000,1,2,1")) is pr.Reject.OUT_OF_RANGE
    assert _reason(pr.frame(b"POS,1,1000,1,2,2")) is pr.Reject.OUT_OF_RANGE
    assert _reason(pr.frame(b"POS,1,-1,1,2,1")) is pr.Reject.OUT_OF_RANGE


def test_line_of_exactly_80_bytes_is_valid_81_is_not():
    body = b"ERR,1,"
    overhead = len(pr.frame(body))
    ok = pr.frame(body + b"a" * (pr.MAX_LINE_BYTES - overhead))
    assert len(ok) == pr.MAX_LINE_BYTES
    assert pr.parse_line(ok, pr.TO_HOST).code == 1
    too = pr.frame(body + b"a" * (pr.MAX_LINE_BYTES - overhead + 1))
    assert _reason(too) is pr.Reject.TOO_LONG
    with pytest.raises(ValueError, match="at most 80"):
        pr.encode(pr.Err(1, "a" * 80))


def test_encode_validates_fields():
    with pytest.raises(ValueError, match="seq"):
        pr.encode(pr.Cmd(70000, 0, 0))
    with pytest.raises(ValueError, match="touch"):
        pr.encode(pr.Pos(1, 2, 3, 4, 2))
    with pytest.raises(ValueError, match="integer"):
        pr.encode(pr.Cmd(1, 0.5, 0))
    with pytest.raises(ValueError, match="text"):
        pr.encode(pr.Err(1, "a,b"))
    with pytest.raises(ValueError, match="direction"):
        pr.parse_line(b"$HELLO*00\n", "sideways")


def test_splitter_cuts_runaway_line_and_recovers():
    splitter = pr.LineSplitter()
    good = pr.encode_pos(1, 2, 3, 4, 1)
    items = list(splitter.feed(b"$" + b"9" * 200))  # no newline yet: cut once
    items += list(splitter.feed(b"9" * 50 + b"\n" + good))
    assert items == [pr.Reject.TOO_LONG, good]


def test_link_stats_counts_and_percentiles():
    stats = pr.LinkStats()
    for reason in pr.Reject:
        stats.discard(reason)
    stats.discard(pr.Reject.BAD_CHECKSUM)
    for k in range(100):
        stats.add_rtt((k + 1) * 1e-3)
    d = stats.as_dict()
    assert d["discards"]["bad_checksum"] == 2 and d["discards_total"] == len(pr.Reject) + 1
    assert d["rtt_p50_ms"] == pytest.approx(50.5) and d["rtt_p99_ms"] == pytest.approx(99.01)
    assert pr.LinkStats().as_dict()["rtt_p50_ms"] is None


def test_link_stats_gaps_by_reason_and_the_longest_gap():
    stats = pr.LinkStats()
    stats.gap(pr.gap_reason(None, False))
    stats.gap(pr.gap_reason(None, True))
    stats.gap(pr.gap_reason(pr.Reject.BAD_CHECKSUM, True))  # a discard names the gap
    for seconds in (0.2, 0.45, 0.1):
        stats.waited(seconds)
    d = stats.as_dict()
    assert d["gaps"] == {**{r: 0 for r in pr.GAP_REASONS}, "silent": 1, "stale": 1,
                         "bad_checksum": 1}
    assert d["gaps_total"] == 3 and d["longest_gap_ms"] == pytest.approx(450.0)
    assert d["longest_gap_s"] == pytest.approx(0.45)
    with pytest.raises(ValueError, match="gap reason 'late' is unknown"):
        stats.gap("late")


def test_link_stats_keep_the_resend_timer_and_the_most_resends_of_one_request():
    stats = pr.LinkStats()
    d = stats.as_dict()
    assert (d["srtt_s"], d["rttvar_s"], d["rto_s"], d["rto_peak_s"]) == (None, None, None, 0.0)
    for resends in (3, 7, 0):
        stats.request_done(resends)
    stats.set_rto(0.002, 0.001, 0.012)
    stats.set_rto(0.001, 0.0005, 0.005)
    d = stats.as_dict()
    assert d["max_consecutive_resends"] == 7
    assert (d["srtt_s"], d["rttvar_s"], d["rto_s"], d["rto_peak_s"]) == (0.001, 0.0005, 0.005,
                                                                        0.012)


@settings(max_examples=100, deadline=None)
@given(st.builds(pr.Pos, seq, st.integers(0, pr.T_US_MODULO - 1), small, small,
                 st.integers(0, 1)), st.sampled_from(CORRUPTIONS))
def test_emulator_corruptions_are_rejected_for_the_logged_reason(msg, kind):
    """The emulator's fault injection produces exactly the reason it logs."""
    bad = corrupt_line(pr.encode(msg), kind)
    splitter = pr.LineSplitter()
    items = list(splitter.feed(bad))
    if kind is pr.Reject.TOO_LONG:
        assert items == [pr.Reject.TOO_LONG]
    else:
        assert len(items) == 1 and pr.try_parse(items[0], pr.TO_HOST) == (None, kind)
