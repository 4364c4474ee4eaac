"""Hostile format-1 checkpoints: ``snnctl-migrate-checkpoint`` refuses them and builds nothing.

A format-1 checkpoint is a pickle. The attacks below once got through the migration, which
unpickled with torch's restricted unpickler widened by snnctl's classes: the pickled state
went into a real ``PlantParams``'s ``__dict__``, and NumPy honoured an instance
``__array_interface__`` there (exit 0 with 32 kB of the process heap in the "plain data"
output; a segfault; an object array of raw heap words). Each file here reproduces one attack,
and each must be refused with exit 2, one line on stderr naming the file, and no output.

The fuzz tests mutate a genuine format-1 file (its bytes; its pickle's opcodes) and build
random pickles of the opcodes the tool allows: the tool must never crash, exit 0 only with an
output that reads back as a valid checkpoint (for byte mutations: the very checkpoint a clean
migration gives) and never leave a partial output.
"""

from __future__ import annotations

import collections
import contextlib
import io
import itertools
import os
import pickle
import pickletools
import random
import struct
import subprocess
import sys
import types
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_checkpoint_safety import format_1_names, rewritten_zip, write_v1

from snnctl.cli import migrate as cli
from snnctl.common import plaindata
from snnctl.physics.params import PlantParams
from snnctl.physics.state_io import generator_from_data, generator_to_data
from snnctl.runs import checkpoint
from snnctl.runs.legacy_pickle import ALLOWED_OPCODES, MAX_DEPTH
from snnctl.runs.migrate import allowed_globals, legacy_globals, migrate_checkpoint
from snnctl.spec import RunSpec

FIXTURE = Path(__file__).parent / "data" / "checkpoint_v2_robust.pt"
"""A genuine checkpoint of a bdm_snn plate run; :func:`write_v1` writes its format-1 twin."""
PICKLE = "v1/data.pkl"
"""The pickle's member in a format-1 archive written as ``v1.pt``."""
HEAP_WORDS = 4000
"""Words of memory the leak attack asked NumPy to read (32,000 bytes)."""
SECRET = np.full(HEAP_WORDS, 0x5EC12E7, dtype=np.uint64)
"""Memory of this process that no file holds: the leak attack's file points at it, so that
the old way of reading it (in this process) would have copied it into the output."""
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
_reconstruct = np.ndarray.__reduce__(np.zeros(1))[0]  # (numpy._core or numpy.core)


# ---------------------------------------------------------------------------------------
# writing crafted pickles
class Reduced:
    """Pickles as ``func(*args)`` and, if ``state`` is not None, ``BUILD state``."""

    def __init__(self, func: Any, args: tuple, state: Any = None):
        self.func, self.args, self.state = func, args, state

    def __reduce__(self):
        return (self.func, self.args) if self.state is None else (self.func, self.args,
                                                                 self.state)


class Raw:
    """Pickles as whatever ``write(pickler)`` writes (opcodes the pickler would not)."""

    def __init__(self, write):
        self.write = write


def new_obj(cls: type, state: Any) -> Raw:
    """Pickles as the pickler writes an instance of ``cls``: ``cls.__new__(cls)`` (``NEWOBJ``),
    then ``BUILD state``."""
    def write(p: pickle._Pickler) -> None:
        p.save(cls)
        p.write(pickle.EMPTY_TUPLE + pickle.NEWOBJ)
        p.save(state)
        p.write(pickle.BUILD)

    return Raw(write)


class RawPickler(pickle._Pickler):
    """The pure-Python pickler (so that :class:`Raw` can write opcodes of its own)."""

    dispatch = dict(pickle._Pickler.dispatch)
    dispatch[Raw] = lambda self, obj: obj.write(self)


RAW_PICKLE = types.ModuleType("raw_pickle")
"""A pickle module for ``torch.save`` whose Pickler is :class:`RawPickler`."""
RAW_PICKLE.Pickler = RawPickler  # type: ignore[attr-defined]


def genuine_state(v1: Path) -> dict:
    """The objects of our own genuine format-1 file (trusted: we wrote it)."""
    with format_1_names():
        return torch.load(v1, weights_only=False)


def save_crafted(state: dict, path: Path) -> Path:
    """``state`` pickled as format 1 does (``torch.save``, snnctl's legacy names)."""
    with format_1_names():
        torch.save(state, path, pickle_module=RAW_PICKLE)
    return path


def array_interface(address: int, typestr: str = "<u8", words: int = HEAP_WORDS) -> Raw:
    """A ``PlantParams`` (an allowed class) whose pickled state is an instance
    ``__array_interface__``: ``np.asarray`` of it reads ``words`` items at ``address``."""
    return new_obj(PlantParams, {"__array_interface__": {
        "data": (address, False), "shape": (words,), "typestr": typestr, "version": 3}})


def ndarray(shape: tuple, dtype: Any, data: bytes) -> Reduced:
    """An ndarray pickled as NumPy pickles one (``_reconstruct`` and its state)."""
    return Reduced(_reconstruct, (np.ndarray, (0,), b"b"), (1, shape, dtype, False, data))


def build_twice(p: pickle._Pickler) -> None:
    """A ``PlantParams`` whose first state sets an instance ``__setstate__`` (``np.dtype``)
    that its second state would call (``__setstate__`` looked up on the instance)."""
    p.save(PlantParams)
    p.write(pickle.EMPTY_TUPLE + pickle.NEWOBJ)
    p.save({"__setstate__": np.dtype})
    p.write(pickle.BUILD)
    p.save(("f8", False, True))
    p.write(pickle.BUILD)


def memo_bomb(p: pickle._Pickler) -> None:
    """A memo index near 2**32: the C unpickler would size its memo array to it."""
    p.write(pickle.NONE + pickle.LONG_BINPUT + struct.pack("<I", 2**32 - 2))


def mt19937_out_of_bounds() -> np.random.Generator:
    """A generator whose position lies far outside its 624-word key (NumPy's setter takes
    it; drawing then reads memory outside the key)."""
    bits = np.random.MT19937(1)
    state = bits.state
    state["state"]["pos"] = 10**8
    bits.state = state
    return np.random.Generator(bits)


def nested(depth: int) -> list:
    out: list = []
    for _ in range(depth):
        out = [out]
    return out


def self_holding() -> list:
    out: list = []
    out.append(out)
    return out


INTERFACE_REFUSED = "obs: unknown field(s) ['__array_interface__'] for PlantParams"

# kind -> (how the genuine state is changed, words the one-line error holds)
ATTACKS = {
    "array_interface_heap_leak": (
        lambda s: s.update(obs=array_interface(SECRET.ctypes.data)), INTERFACE_REFUSED),
    "array_interface_segfault": (
        lambda s: s.update(obs=array_interface(16)), INTERFACE_REFUSED),
    "array_interface_object_array": (
        lambda s: s.update(obs=array_interface(SECRET.ctypes.data, typestr="|O8")),
        INTERFACE_REFUSED),
    "array_interface_in_the_spec": (
        lambda s: object.__setattr__(s["spec"], "plant", array_interface(SECRET.ctypes.data)),
        "spec.plant: unknown field(s) ['__array_interface__'] for PlantParams"),
    "setstate_given_twice": (
        lambda s: s.update(obs=Raw(build_twice)), "is given its state twice"),
    "dict_and_class_payload": (
        lambda s: s.update(spec=new_obj(RunSpec, {**vars(s["spec"]), "__dict__": {},
                                                  "__class__": PlantParams})),
        "spec: unknown field(s) ['__class__', '__dict__'] for RunSpec"),
    "object_dtype_array": (
        lambda s: s.update(obs=ndarray((4,), Reduced(np.dtype, ("O8", False, True),
                                                     (3, "|", None, None, None, -1, -1, 63)),
                                       struct.pack("<4Q", *[id(s)] * 4))),
        "obs dtype: a dtype that is not one of"),
    "length_mismatch": (
        lambda s: s.update(obs=ndarray((100,), np.dtype("f8"), bytes(16))),
        "obs: 16 bytes of data for 100 <f8 elements"),
    "huge_shape": (
        lambda s: s.update(obs=ndarray((2**40, 2**20), np.dtype("f8"), bytes(16))),
        "refused before allocating it"),
    "unknown_global": (
        lambda s: s.update(obs=Reduced(eval, ("1",))), "eval'], which a format-1 snnctl"),
    "unknown_global_os": (
        lambda s: s["trajectory"].update(x=Reduced(os.system, ("true",))),
        f"it names ['{os.system.__module__}.system']"),
    "tensor_view_outside_its_storage": (
        lambda s: s.update(obs=Reduced(torch._utils._rebuild_tensor_v2, (
            torch.zeros(4)._typed_storage(), 2, (100,), (1,), False,
            collections.OrderedDict()))),
        "its view reaches element 101 of a storage of 4"),
    "bools_neither_0_nor_1": (
        lambda s: s["trajectory"].update(failed=ndarray((2,), np.dtype("b1"), b"\x00\x02")),
        "bools that are neither 0 nor 1"),
    "generator_position_outside_its_key": (
        lambda s: s["env"]["batch"].noise.generators.__setitem__(0, mt19937_out_of_bounds()),
        "noise.generators[0].state.pos: expected an integer in [0, 624]"),
    "memo_bomb": (lambda s: s.update(obs=Raw(memo_bomb)), "stores memo entry 4294967294"),
    "self_holding_list": (
        lambda s: s["controller"].update(loop=self_holding()), "a container that holds itself"),
    "deep_nesting": (
        lambda s: s["controller"].update(deep=nested(2 * MAX_DEPTH)),
        f"nested more than {MAX_DEPTH} deep"),
    "huge_integer": (lambda s: s.update(step=2**4000), "an integer of 4001 bits"),
}


# ---------------------------------------------------------------------------------------
# fixtures and checks
@pytest.fixture(scope="module")
def genuine(tmp_path_factory) -> Path:
    """A genuine format-1 file (the fixture run's state, as format 1 wrote it)."""
    return write_v1(FIXTURE, tmp_path_factory.mktemp("genuine") / "v1.pt")


@pytest.fixture(scope="module")
def clean(genuine, tmp_path_factory) -> tuple:
    """The stored form of what a clean migration of :func:`genuine` gives."""
    out = tmp_path_factory.mktemp("clean") / "new.pt"
    migrate_checkpoint(genuine, out)
    return stored(checkpoint.read_checkpoint(out))


def stored(ck: checkpoint.Checkpoint) -> tuple:
    """A checkpoint as (its JSON text, its tensor buffers as bytes): equal iff equal."""
    data = plaindata.to_stored(plaindata.fields_to_plain(ck, "checkpoint"))
    return data["json"], {k: (str(v.dtype), v.numpy().tobytes())
                          for k, v in data["tensors"].items()}


def run_main(old: Path, new: Path) -> tuple[int, str]:
    """(exit code, stderr) of the command run in this process."""
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main([str(old), str(new)])
    return code, err.getvalue()


def assert_refused(code: int, err: str, old: Path, new: Path) -> None:
    """Exit 2, one line naming the file (the tool's own error), no output left behind."""
    assert code == cli.EXIT_REFUSED, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"{cli.PROG}: error: checkpoint {old}: "), err
    assert cli.INTERNAL_ERROR not in err, err
    assert not new.exists()
    assert [p.name for p in new.parent.iterdir()] == [], "a partial output was left"


# ---------------------------------------------------------------------------------------
# the attacks
def test_the_array_interface_attack_is_live(tmp_path):
    """The guard of the tests below: the old way of reading format 1 (torch's restricted
    unpickler widened by snnctl's classes) puts the pickled state into a real PlantParams's
    ``__dict__``, and NumPy reads the memory its instance ``__array_interface__`` names
    (here, safely, :data:`SECRET`, memory of this process that the file does not hold)."""
    change, _ = ATTACKS["array_interface_heap_leak"]
    state: dict = {}
    change(state)
    path = save_crafted(state, tmp_path / "live.pt")
    with torch.serialization.safe_globals(list(legacy_globals())):
        state = torch.load(path, weights_only=True)
    assert type(state["obs"]) is PlantParams and "__array_interface__" in vars(state["obs"])
    np.testing.assert_array_equal(np.asarray(state["obs"]), SECRET)


@pytest.mark.parametrize("kind", sorted(ATTACKS))
def test_a_hostile_file_is_refused_in_one_line_and_writes_nothing(kind, genuine, tmp_path):
    change, words = ATTACKS[kind]
    state = genuine_state(genuine)
    change(state)
    old = save_crafted(state, tmp_path / f"{kind}.pt")
    new = tmp_path / "out" / "new.pt"
    new.parent.mkdir()
    code, err = run_main(old, new)
    assert_refused(code, err, old, new)
    assert words in err, err


def test_the_genuine_file_converts_to_the_clean_checkpoint(genuine, clean, tmp_path):
    """(The guard of the attack files: the same file untouched converts, exit 0.)"""
    state = genuine_state(genuine)
    old = save_crafted(state, tmp_path / "resaved.pt")
    code, err = run_main(old, tmp_path / "new.pt")
    assert code == 0, err
    assert "WARNING" in err and "trust" in err
    assert stored(checkpoint.read_checkpoint(tmp_path / "new.pt")) == clean


@pytest.mark.parametrize("old, new", [(b"v1/data.pkl", b"w1/data.pkl"),
                                      (b"v1/data.pkl", b"\xf6\xf6/data.pkl")])
def test_a_member_whose_header_does_not_match_the_directory_is_refused(genuine, tmp_path,
                                                                       old, new):
    """The local header of the pickle's member names another file than the zip's directory
    (its CRC-32 still matches): refused in one line (found by fuzzing)."""
    raw = genuine.read_bytes()
    path = tmp_path / "renamed.pt"
    path.write_bytes(raw.replace(old, new, 1))  # (the local header comes first)
    (tmp_path / "out").mkdir()
    code, err = run_main(path, tmp_path / "out" / "new.pt")
    assert_refused(code, err, path, tmp_path / "out" / "new.pt")
    assert "damaged" in err or "unknown member" in err


def test_a_zip_version_zipfile_does_not_read_is_refused(genuine, tmp_path):
    """A central directory entry asking for zip version 6.4 (zipfile raises
    NotImplementedError): refused in one line, here and by every reader of checkpoints
    (found by fuzzing)."""
    raw = bytearray(genuine.read_bytes())
    entry = raw.index(b"PK\x01\x02")
    raw[entry + 6:entry + 8] = struct.pack("<H", 64)  # version needed to extract
    path = tmp_path / "v64.pt"
    path.write_bytes(bytes(raw))
    (tmp_path / "out").mkdir()
    code, err = run_main(path, tmp_path / "out" / "new.pt")
    assert_refused(code, err, path, tmp_path / "out" / "new.pt")
    assert "not a zip archive" in err
    with pytest.raises(checkpoint.CheckpointError, match="not a zip archive"):
        checkpoint.read_checkpoint(path)


def test_a_file_larger_than_the_cap_is_refused_before_it_is_read(genuine, tmp_path,
                                                                 monkeypatch):
    from snnctl.runs import migrate as m

    monkeypatch.setattr(m, "MAX_INPUT_BYTES", genuine.stat().st_size - 1)
    (tmp_path / "out").mkdir()
    code, err = run_main(genuine, tmp_path / "out" / "new.pt")
    assert_refused(code, err, genuine, tmp_path / "out" / "new.pt")
    assert "files of at most" in err


def test_generator_states_are_bounded_for_format_2_too():
    """The generator check the migration relies on (positions inside the generator's
    buffers) guards every reader of a saved env state."""
    data = generator_to_data(np.random.Generator(np.random.MT19937(3)))
    data["state"]["pos"] = -10**8
    with pytest.raises(ValueError, match=r"state.pos: expected an integer in \[0, 624\]"):
        generator_from_data(data)
    philox = generator_to_data(np.random.Generator(np.random.Philox(3)))
    with pytest.raises(ValueError, match=r"buffer_pos: expected an integer in \[0, 4\]"):
        generator_from_data({**philox, "buffer_pos": 10**6})
    with pytest.raises(ValueError, match="expected the entries"):
        generator_from_data({**philox, "extra": 1})


# ---------------------------------------------------------------------------------------
# fuzzing
def encode(op: pickletools.OpcodeInfo, arg: Any) -> bytes:
    """One opcode and its argument as pickle bytes (the opcodes of ALLOWED_OPCODES)."""
    code = op.code.encode("latin-1")
    kind = op.arg.name if op.arg is not None else None
    if kind is None:
        return code
    if kind in ("uint1", "uint2", "int4", "uint4"):
        return code + struct.pack({"uint1": "<B", "uint2": "<H", "int4": "<i",
                                   "uint4": "<I"}[kind], arg)
    if kind in ("long1", "long4"):
        raw = pickle.encode_long(arg)
        return code + struct.pack("<B" if kind == "long1" else "<i", len(raw)) + raw
    if kind == "float8":
        return code + struct.pack(">d", arg)
    if kind == "unicodestring4":
        raw = arg.encode("utf-8", "surrogatepass")
        return code + struct.pack("<I", len(raw)) + raw
    if kind == "stringnl_noescape_pair":
        module, name = arg.split(" ", 1)
        return code + f"{module}\n{name}\n".encode()
    raise AssertionError(kind)


OPCODES = {op.name: op for op in pickletools.opcodes if op.name in ALLOWED_OPCODES}
ARG_RANGES = {"uint1": (0, 2**8 - 1), "uint2": (0, 2**16 - 1), "int4": (-2**31, 2**31 - 1),
              "uint4": (0, 2**32 - 1), "long1": (-2**200, 2**200), "long4": (-2**200, 2**200)}
GLOBALS = [" ".join(g.rsplit(".", 1)) for g in allowed_globals()] + ["builtins eval",
                                                                    "os system"]
"""GLOBAL arguments (``module name``) the fuzzers draw: every allowed global, and two not."""
MEMO_OPS = ("BINPUT", "LONG_BINPUT", "PROTO")
"""Opcodes whose argument the crash test leaves alone (it changes values, not the memo)."""


def arg_for(op: pickletools.OpcodeInfo) -> st.SearchStrategy:
    """A strategy for an argument of ``op``."""
    kind = op.arg.name if op.arg is not None else None
    if kind is None:
        return st.none()
    if kind in ARG_RANGES:
        return st.integers(*ARG_RANGES[kind])
    if kind == "float8":
        return st.floats(allow_nan=True)
    if kind == "unicodestring4":
        return st.sampled_from(["version", "spec", "obs", "f8", "<", "latin1", "storage", "0",
                                "cpu", "b", ""]) | st.text(max_size=8)
    return st.sampled_from(GLOBALS)


@st.composite
def op_and_arg(draw) -> tuple[pickletools.OpcodeInfo, Any]:
    op = draw(st.sampled_from(sorted(OPCODES.values(), key=lambda o: o.name)))
    return op, draw(arg_for(op))


def renumbered(ops: list) -> list:
    """``ops`` with the memo stored 0, 1, 2, ... again as the pickler numbers it (a fetch
    follows its entry's new number), so that a mutation reaches the unpickler."""
    latest: dict[int, int] = {}
    out = []
    puts = 0
    for op, arg in ops:
        if op.name in ("BINPUT", "LONG_BINPUT"):
            latest[arg] = puts
            op, arg = OPCODES["BINPUT" if puts < 2**8 else "LONG_BINPUT"], puts
            puts += 1
        elif op.name in ("BINGET", "LONG_BINGET") and arg in latest:
            arg = latest[arg]
            op = OPCODES["BINGET" if arg < 2**8 else "LONG_BINGET"]
        out.append((op, arg))
    return out


@pytest.fixture(scope="module")
def genuine_ops(genuine) -> list:
    """The genuine pickle as (opcode, argument) pairs (and a check of :func:`encode`)."""
    with zipfile.ZipFile(genuine) as z:
        data = z.read(PICKLE)
    ops = [(op, arg) for op, arg, _ in pickletools.genops(data)]
    assert b"".join(encode(op, arg) for op, arg in ops) == data
    return ops


@pytest.fixture(scope="module")
def workdir(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz")


_names = itertools.count()


def check_fuzzed(raw: bytes, workdir: Path, clean: tuple | None) -> int:
    """Run the command on ``raw``: exit 2 refused cleanly, or exit 0 with an output that
    reads back (equal to ``clean`` when given; else equal to converting it again)."""
    n = next(_names)
    old, out = workdir / f"old{n}.pt", workdir / f"out{n}"
    out.mkdir()
    new = out / "new.pt"
    old.write_bytes(raw)
    try:
        code, err = run_main(old, new)
        if code != 0:
            assert_refused(code, err, old, new)
            return code
        got = stored(checkpoint.read_checkpoint(new))
        if clean is not None:
            assert got == clean
        else:
            again = out / "again.pt"
            assert run_main(old, again)[0] == 0
            assert stored(checkpoint.read_checkpoint(again)) == got
        return code
    finally:
        old.unlink()
        for p in out.iterdir():
            p.unlink()
        out.rmdir()


FUZZ = settings(max_examples=100, deadline=None, derandomize=True,
                suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])


@FUZZ
@given(data=st.data())
def test_fuzz_file_bytes(genuine, clean, workdir, data):
    """Bytes of the file changed (anywhere, and often in the zip's directory at its end):
    refused, or the very checkpoint a clean migration gives."""
    raw = bytearray(genuine.read_bytes())
    n = len(raw)
    where = st.integers(0, n - 1) | st.integers(max(0, n - 4096), n - 1) | st.integers(0, 512)
    for _ in range(data.draw(st.integers(1, 4))):
        raw[data.draw(where)] ^= data.draw(st.integers(1, 255))
    if data.draw(st.booleans()):
        raw = raw[:data.draw(st.integers(0, n))]
    check_fuzzed(bytes(raw), workdir, clean)


@settings(FUZZ, max_examples=150)
@given(data=st.data())
def test_fuzz_pickle_opcodes(genuine, genuine_ops, workdir, data):
    """The genuine pickle with opcodes deleted, repeated, swapped, inserted or given other
    arguments (in an intact archive): refused, or a checkpoint that reads back."""
    ops = list(genuine_ops)
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(ops) - 1))
        action = data.draw(st.sampled_from(["delete", "repeat", "swap", "insert", "argument"]))
        if action == "delete":
            del ops[i]
        elif action == "repeat":
            ops.insert(i, ops[i])
        elif action == "swap" and i + 1 < len(ops):
            ops[i], ops[i + 1] = ops[i + 1], ops[i]
        elif action == "insert":
            ops.insert(i, data.draw(op_and_arg()))
        elif action == "argument":
            ops[i] = (ops[i][0], data.draw(arg_for(ops[i][0])))
    if data.draw(st.integers(0, 3)):  # (mostly: else the memo check refuses most of them)
        ops = renumbered(ops)
    pkl = b"".join(encode(op, arg) for op, arg in ops)
    check_fuzzed(rewritten_zip(genuine.read_bytes(), {PICKLE: pkl}), workdir, None)


@settings(FUZZ, max_examples=80)
@given(body=st.lists(op_and_arg(), max_size=40), named=st.booleans())
def test_fuzz_random_pickles(genuine, workdir, body, named):
    """Random pickles of the allowed opcodes, naming allowed globals (and a few others; if
    ``named``, the RunSpec that makes a file look like format 1), in an intact archive:
    refused (exit 2), or a checkpoint that reads back."""
    head = [(OPCODES["GLOBAL"], "snnctl.runner RunSpec"), (OPCODES["POP"], None)] if named \
        else []
    ops = renumbered([(OPCODES["PROTO"], 2), *head, *body, (OPCODES["STOP"], None)])
    pkl = b"".join(encode(op, arg) for op, arg in ops)
    check_fuzzed(rewritten_zip(genuine.read_bytes(), {PICKLE: pkl}), workdir, None)


# ---------------------------------------------------------------------------------------
# in a process of their own: no crash, whatever the file
DRIVER = """
import sys
from snnctl.cli.migrate import main
for old in sys.argv[1:]:
    code = main([old, old + ".new"])
    print("RESULT", code, old, flush=True)
"""


@pytest.mark.slow
def test_hostile_and_fuzzed_files_never_crash_the_process(genuine, genuine_ops, tmp_path):
    """Every attack file and a few dozen mutated files, one after the other in one process
    (a crash would end it early): each exits 2 or 0, none with a signal. Then the real
    command on the file that once segfaulted it: exit 2, one line, no output."""
    files = []
    for kind, (change, _) in sorted(ATTACKS.items()):
        state = genuine_state(genuine)
        change(state)
        files.append(save_crafted(state, tmp_path / f"{kind}.pt"))
    rng = random.Random(0)
    raw = genuine.read_bytes()
    for i in range(30):
        ops = list(genuine_ops)
        j = rng.randrange(len(ops))
        op, arg = ops[j]
        if op.arg is not None and op.arg.name in ARG_RANGES and op.name not in MEMO_OPS:
            low, high = ARG_RANGES[op.arg.name]
            ops[j] = (op, min(max(arg + rng.choice([-1, 1, 7]), low), high))
        if i % 2:
            del ops[rng.randrange(len(ops))]
        pkl = b"".join(encode(o, a) for o, a in ops)
        path = tmp_path / f"mutated{i}.pt"
        path.write_bytes(rewritten_zip(raw, {PICKLE: pkl}))
        files.append(path)
    proc = subprocess.run([sys.executable, "-c", DRIVER, *map(str, files)], env=ENV,
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    codes = {line.split(" ", 2)[2]: line.split(" ", 2)[1]
             for line in proc.stdout.splitlines() if line.startswith("RESULT ")}
    assert sorted(codes) == sorted(map(str, files))
    for f in files[:len(ATTACKS)]:
        assert codes[str(f)] == "2" and not Path(f"{f}.new").exists()
    assert set(codes.values()) <= {"0", "2"}

    segfault = tmp_path / "array_interface_segfault.pt"
    real = subprocess.run([sys.executable, "-m", "snnctl.cli.migrate", str(segfault),
                           str(tmp_path / "out.pt")], env=ENV, capture_output=True, text=True,
                          timeout=300)
    assert real.returncode == 2, real.stderr
    assert real.stderr.count("\n") == 1 and "Traceback" not in real.stderr
    assert real.stderr.startswith(f"{cli.PROG}: error: checkpoint {segfault}: ")
    assert not (tmp_path / "out.pt").exists() and real.stdout == ""
