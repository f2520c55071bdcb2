"""Every message type with all its fields: each field's type and static
plausibility range (ids in 0..N−1, ticks bounded, seqs below 2⁵³, floats finite
and within a declared magnitude, lists bounded by N or D; a controller's
telemetry is a bounded map whose names the receiver checks against its spec).

A field's type is data (:class:`Id`, :class:`Vec`, …); :func:`compile_schema`
turns a schema and a run's :class:`Dims` into checkers.  A checker returns the
value (lists of numbers as floats) or :data:`BAD`.  Sizes are ``"N"`` (agents),
``"D"`` (dimension), ``"W"`` (pose width: 3 for unicycles, else D), ``"N*W"``
or an int.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["BAD", "Dims", "FieldSpec", "Schema", "SCHEMAS", "compile_schema", "TICK_MAX", "SEQ_MAX",
           "POSITION_MAX_M", "SPEED_MAX_M_S", "ANGLE_MAX_RAD", "TIME_MAX_S", "COUNT_MAX", "FAULT_LOG_MAX", "INTEGRITY_MAX",
           "TEL_MAX", "Id", "Int", "Tick", "Seq", "Num", "Bool", "Str", "Vec", "Rows", "Ids", "Seqs", "Counts",
           "Records", "Tel"]

#: What a checker returns for a value outside its field's type or range.
BAD: Any = type("Bad", (), {"__repr__": lambda self: "BAD"})()

TICK_MAX = 2**31 - 1          #: ticks of a run whose tick count is not known
SEQ_MAX = 2**53 - 1           #: event seqs (exact in a double)
COUNT_MAX = 2**53 - 1         #: counters
POSITION_MAX_M = 1e6          #: positions, relative positions, distances [m]
SPEED_MAX_M_S = 1e4           #: inputs and commands [m/s, rad/s]
ANGLE_MAX_RAD = 1e3           #: headings [rad] (wrapped to (−π, π] by the plant)
TIME_MAX_S = 1e9              #: simulated time and periods [s]
FAULT_LOG_MAX = 256           #: fault log entries an agent reports (its newest)
INTEGRITY_MAX = 64            #: integrity findings an agent reports
TEL_MAX = 1e15                #: a controller's telemetry numbers, whatever their unit (finite ones)


@dataclass(frozen=True)
class Dims:
    """What a run's plausibility ranges depend on."""

    n: int                        #: agents
    dim: int                      #: D
    pose_width: int               #: 3 (unicycle) or D
    ticks: int = TICK_MAX         #: the run's tick count (a tick is ≤ it)

    def size(self, s: int | str) -> int:
        if isinstance(s, int):
            return s
        return {"N": self.n, "D": self.dim, "W": self.pose_width, "N*W": self.n * self.pose_width}[s]


Checker = Callable[[Any], Any]


def _int_range(lo: int, hi: int) -> Checker:
    def check(v):
        return v if type(v) is int and lo <= v <= hi else BAD
    return check


@dataclass(frozen=True)
class Id:
    """An agent id, 0..N−1 (``world``: also −1, the world as a link endpoint)."""
    world: bool = False

    def compile(self, d: Dims) -> Checker:
        return _int_range(-1 if self.world else 0, d.n - 1)

    def text(self) -> str:
        return "int -1..N-1" if self.world else "int 0..N-1"


@dataclass(frozen=True)
class Int:
    lo: int
    hi: int

    def compile(self, d: Dims) -> Checker:
        return _int_range(self.lo, self.hi)

    def text(self) -> str:
        return f"int {self.lo}..{self.hi}"


@dataclass(frozen=True)
class Tick:
    """A tick, ``lo``..the run's tick count."""
    lo: int = 0

    def compile(self, d: Dims) -> Checker:
        return _int_range(self.lo, d.ticks)

    def text(self) -> str:
        return f"int {self.lo}..ticks"


@dataclass(frozen=True)
class Seq:
    def compile(self, d: Dims) -> Checker:
        return _int_range(0, SEQ_MAX)

    def text(self) -> str:
        return "int 0..2^53-1"


@dataclass(frozen=True)
class Num:
    """A finite number (int or float; bool is not one) in ``lo``..``hi``."""
    hi: float
    lo: float | None = None       #: default −hi

    def compile(self, d: Dims) -> Checker:
        lo, hi = (-self.hi if self.lo is None else self.lo), self.hi

        def check(v):
            t = type(v)
            return v if (t is float or t is int) and lo <= v <= hi else BAD   # NaN fails both
        return check

    def text(self) -> str:
        return f"number {-self.hi if self.lo is None else self.lo:g}..{self.hi:g}"


@dataclass(frozen=True)
class Bool:
    def compile(self, d: Dims) -> Checker:
        return lambda v: v if type(v) is bool else BAD

    def text(self) -> str:
        return "bool"


@dataclass(frozen=True)
class Str:
    max_len: int
    choices: tuple[str, ...] | None = None

    def compile(self, d: Dims) -> Checker:
        n, choices = self.max_len, self.choices

        def check(v):
            if type(v) is not str or len(v) > n or (choices is not None and v not in choices):
                return BAD
            return v
        return check

    def text(self) -> str:
        return f"str ≤ {self.max_len}" + (f" in {'|'.join(self.choices)}" if self.choices else "")


_NUMS = frozenset({float, int})


def _floats(v: list, length: int | None, mag: float):
    """``v`` as a list of ``length`` finite floats within ±mag, else BAD."""
    if type(v) is not list or (length is not None and len(v) != length):
        return BAD
    if len(v) > 8:                    # long lists: C-speed checks
        types = set(map(type, v))
        if types != {float}:
            if not types <= _NUMS:
                return BAD
            v = [float(x) for x in v]
        if v:
            s = sum(v)
            if s - s != 0.0 or min(v) < -mag or max(v) > mag:    # s − s is NaN for an inf or a NaN
                return BAD
        return v
    ints = False
    for x in v:
        t = type(x)
        if t is not float:
            if t is not int:
                return BAD
            ints = True
        if not -mag <= x <= mag:      # NaN fails it too
            return BAD
    return [float(x) for x in v] if ints else v


@dataclass(frozen=True)
class Vec:
    """A list of ``length`` finite numbers within ±``mag`` (decoded as floats)."""
    length: int | str
    mag: float

    def compile(self, d: Dims) -> Checker:
        length, mag = d.size(self.length), self.mag
        return lambda v: _floats(v, length, mag)

    def text(self) -> str:
        return f"{self.length} numbers within ±{self.mag:g}"


@dataclass(frozen=True)
class Rows:
    """At most ``max_len`` rows of ``width`` numbers within ±``mag`` (``nullable``: a row may be null)."""
    max_len: int | str
    width: int | str
    mag: float
    nullable: bool = False

    def compile(self, d: Dims) -> Checker:
        n, width, mag, nullable = d.size(self.max_len), d.size(self.width), self.mag, self.nullable

        def check(v):
            if type(v) is not list or len(v) > n:
                return BAD
            out = v
            for j, row in enumerate(v):
                if row is None and nullable:
                    continue
                r = _floats(row, width, mag)
                if r is BAD:
                    return BAD
                if r is not row:
                    if out is v:
                        out = list(v)
                    out[j] = r
            return out
        return check

    def text(self) -> str:
        return (f"≤ {self.max_len} rows of {self.width} numbers within ±{self.mag:g}"
                + (" (or null)" if self.nullable else ""))


@dataclass(frozen=True)
class Ids:
    """At most ``max_len`` distinct agent ids."""
    max_len: int | str = "N"

    def compile(self, d: Dims) -> Checker:
        n, hi = d.size(self.max_len), d.n - 1

        def check(v):
            if type(v) is not list or len(v) > n:
                return BAD
            if len(v) > 16:
                if set(map(type, v)) != {int} or min(v) < 0 or max(v) > hi:
                    return BAD
            else:
                for j in v:
                    if type(j) is not int or not 0 <= j <= hi:
                        return BAD
            return v if len(set(v)) == len(v) else BAD
        return check

    def text(self) -> str:
        return f"≤ {self.max_len} distinct ids 0..N-1"


@dataclass(frozen=True)
class Seqs:
    """One event seq per agent (``length`` of them)."""
    length: int | str = "N"

    def compile(self, d: Dims) -> Checker:
        n = d.size(self.length)

        def check(v):
            if type(v) is not list or len(v) != n:
                return BAD
            if n > 16:
                if v and (set(map(type, v)) != {int} or min(v) < 0 or max(v) > SEQ_MAX):
                    return BAD
            else:
                for s in v:
                    if type(s) is not int or not 0 <= s <= SEQ_MAX:
                        return BAD
            return v
        return check

    def text(self) -> str:
        return f"{self.length} ints 0..2^53-1"


@dataclass(frozen=True)
class Counts:
    """Named counters: a map of short names to ints, nested up to ``depth`` maps, at most
    ``max_items`` entries in all."""
    max_items: int = 256
    depth: int = 2

    def compile(self, d: Dims) -> Checker:
        max_items, depth = self.max_items, self.depth

        def walk(v, level, budget):
            if type(v) is not dict or level > depth:
                return -1
            for key, x in v.items():
                budget -= 1
                if budget < 0 or type(key) is not str or len(key) > 64:
                    return -1
                if type(x) is int:
                    if not -COUNT_MAX <= x <= COUNT_MAX:
                        return -1
                else:
                    budget = walk(x, level + 1, budget)
                    if budget < 0:
                        return -1
            return budget

        return lambda v: v if walk(v, 1, max_items) >= 0 else BAD

    def text(self) -> str:
        return f"map of counters (≤ {self.max_items} entries, {self.depth} levels)"


@dataclass(frozen=True)
class Records:
    """At most ``max_len`` maps, each with the declared ``fields`` (a nested schema)."""
    max_len: int | str
    fields: tuple["FieldSpec", ...]

    def compile(self, d: Dims) -> Checker:
        n = d.size(self.max_len)
        checks = [(f.name, f.required, f.nullable, f.type.compile(d)) for f in self.fields]
        names = {f.name for f in self.fields}

        def check(v):
            if type(v) is not list or len(v) > n:
                return BAD
            for rec in v:
                if type(rec) is not dict or not rec.keys() <= names:
                    return BAD
                for name, required, nullable, chk in checks:
                    x = rec.get(name, BAD)
                    if x is BAD:
                        if required:
                            return BAD
                    elif not (x is None and nullable) and chk(x) is BAD:
                        return BAD
            return v
        return check

    def text(self) -> str:
        return f"≤ {self.max_len} records {{{', '.join(f.name for f in self.fields)}}}"


@dataclass(frozen=True)
class Tel:
    """A controller's telemetry: at most ``max_items`` short names, each to a bool, an int
    within ±2⁵³, a float (finite within ±``mag``, or ±inf or NaN: a value the controller
    does not have) or D finite numbers within ±``mag`` (decoded as floats).  The protocol
    names no field: which names and kinds a run carries is its controller's spec, which
    the receiver checks (:func:`swarm.control.check_telemetry`)."""
    max_items: int = 64
    name_len: int = 32
    mag: float = TEL_MAX

    def compile(self, d: Dims) -> Checker:
        max_items, name_len, mag, dim = self.max_items, self.name_len, self.mag, d.dim
        inf = float("inf")

        def check(v):
            if type(v) is not dict or len(v) > max_items:
                return BAD
            out = v
            for name, x in v.items():
                if type(name) is not str or len(name) > name_len:
                    return BAD
                t = type(x)
                if t is bool:
                    continue
                if t is float:
                    if -mag <= x <= mag or x != x or x == inf or x == -inf:
                        continue
                    return BAD
                if t is int:
                    if -COUNT_MAX <= x <= COUNT_MAX:
                        continue
                    return BAD
                r = _floats(x, dim, mag)
                if r is BAD:
                    return BAD
                if r is not x:
                    if out is v:
                        out = dict(v)
                    out[name] = r
            return out
        return check

    def text(self) -> str:
        return (f"map of ≤ {self.max_items} names to bools, ints, numbers (±inf, NaN too) or "
                f"D numbers within ±{self.mag:g}")


FieldType = Id | Int | Tick | Seq | Num | Bool | Str | Vec | Rows | Ids | Seqs | Counts | Records | Tel


@dataclass(frozen=True)
class FieldSpec:
    name: str
    type: FieldType
    doc: str = ""
    required: bool = True
    nullable: bool = False        #: None is a value too


@dataclass(frozen=True)
class Schema:
    kind: str
    fields: tuple[FieldSpec, ...]
    doc: str

    @property
    def names(self) -> frozenset[str]:
        return frozenset(f.name for f in self.fields)

    @property
    def required(self) -> frozenset[str]:
        return frozenset(f.name for f in self.fields if f.required)


def F(name: str, type_: FieldType, doc: str = "", *, required: bool = True, nullable: bool = False) -> FieldSpec:
    return FieldSpec(name, type_, doc, required, nullable)


def _schema(kind: str, doc: str, *fields: FieldSpec) -> Schema:
    return Schema(kind, tuple(fields), doc)


_POS = POSITION_MAX_M
_CHANNELS = ("event", "sense", "cmd")

FAULT_ENTRY = (
    F("tick", Tick(), "the message's sent tick (None: not known)", nullable=True),
    F("channel", Str(8, _CHANNELS)),
    F("sender", Id(world=True), "-1: the world"),
    F("receiver", Id(world=True), "-1: the world"),
    F("seq", Seq(), nullable=True),
    F("action", Str(64), "drop, delay, duplicate, reorder, reject, …"),
    F("delay_ticks", Int(0, TICK_MAX)),
    F("delay_ms", Num(TIME_MAX_S * 1e3, lo=0.0)),
    F("copies", Int(0, 1 << 16)),
)

INTEGRITY_ENTRY = (
    F("kind", Str(48)),
    F("key", Str(48)),
    F("tick", Tick(lo=-1), "the first tick it was seen at", nullable=True),
    F("count", Int(1, COUNT_MAX)),
)

PROCESS_ACTION = (
    F("tick", Tick()),
    F("agent", Id()),
    F("action", Str(32, ("killed", "frozen", "resumed", "killed for restart", "restarted"))),
    F("pid", Int(0, 2**31 - 1), nullable=True),
)

SCHEMAS: dict[str, Schema] = {s.kind: s for s in (
    _schema("clock", "world → all: open a phase (1, 2; 0 in realtime) of tick k, or end the run",
            F("k", Tick()), F("t", Num(TIME_MAX_S, lo=0.0), "k·dt [s]"), F("phase", Int(0, 2)),
            F("seqs", Seqs("N"), "latest event seq of every agent (phase 1: up to tick k−1, 2: up to k)"),
            F("end", Bool())),
    _schema("sense_q", "agent i → world: what agent i senses at tick k (−1: the latest, realtime)",
            F("i", Id()), F("k", Tick(lo=-1)), F("nbrs", Ids("N"), "the neighbours whose positions it asks for"),
            F("ahead", Bool(), "sent with the cmd of tick k − 1: answered as the world opens tick k (lockstep)",
              required=False)),
    _schema("sense", "world → agent i: its point p, heading θ, and r_ij = p_j − p_i per asked neighbour",
            F("i", Id()), F("k", Tick()), F("p", Vec("D", _POS)), F("theta", Num(ANGLE_MAX_RAD)),
            F("r", Rows("N", "D", 2 * _POS, nullable=True), "null: out of sensing range")),
    _schema("event", "agent i → neighbours: trigger event seq at tick k",
            F("i", Id()), F("seq", Seq()), F("k", Tick())),
    _schema("ready", "agent i → world: phase 1 done (whether it triggered, its latest seq)",
            F("i", Id()), F("k", Tick()), F("triggered", Bool()), F("seq", Seq())),
    _schema("cmd", "agent i → world: tick k's input and command, and its controller's telemetry",
            F("i", Id()), F("k", Tick()),
            F("u", Vec("D", SPEED_MAX_M_S), "single-integrator input [m/s]"),
            F("cmd", Vec(2, SPEED_MAX_M_S), "(v, ω) for unicycles, zeros otherwise"),
            F("tel", Tel(), "the controller's telemetry of tick k, by its spec's names (counters included)"),
            F("period_s", Num(TIME_MAX_S, lo=0.0), "realtime: the agent's last loop period (0 in lockstep)"),
            F("seq", Seq(), "its latest event seq, through tick k (announces its events in realtime)"),
            F("dropout", Bool(), "a held input (no sense this tick)", required=False)),
    _schema("state", "world → monitor, viewers: the poses after tick k's step",
            F("k", Tick()), F("t", Num(TIME_MAX_S, lo=0.0)), F("n", Int(1, 1 << 20), "N"),
            F("pose", Vec("N*W", _POS), "N poses, flat")),
    _schema("stats", "agent i → world at the end of the run",
            F("i", Id()), F("faults", Counts(), "fault counters per channel"),
            F("agent", Counts(), "loop statistics"), F("messages", Counts(), "accepted and rejected messages"),
            F("fault_log", Records(FAULT_LOG_MAX, FAULT_ENTRY), "its newest injected faults"),
            F("integrity", Records(INTEGRITY_MAX, INTEGRITY_ENTRY), "what it saw that the run does not produce")),
    _schema("faults_q", "world → injector: do tick k's process faults",
            F("k", Tick())),
    _schema("faults_done", "injector → world: what was done at tick k",
            F("k", Tick()), F("done", Records("N", PROCESS_ACTION))),
)}


#: Inline checks of :func:`compile_schema` (a decoder tests these without a call).
INT, BOOL, NUM, CALL = 0, 1, 2, 3


def compile_schema(schema: Schema, dims: Dims) -> tuple[tuple[str, bool, int, Any, Any, Checker], ...]:
    """``(field, required, tag, lo, hi, checker)`` per field: ``tag`` INT, BOOL or NUM
    (with ``lo``..``hi``) for a decoder to test inline, else CALL (``checker(value)``);
    ``checker`` always does the whole test (a nullable field's lets None through)."""
    out = []
    for f in schema.fields:
        chk = f.type.compile(dims)
        if f.nullable:
            chk = (lambda c: lambda v: v if v is None else c(v))(chk)
        tag, lo, hi = CALL, None, None
        if not f.nullable:
            t = f.type
            if isinstance(t, (Id, Int, Tick, Seq)):
                tag, (lo, hi) = INT, _int_bounds(t, dims)
            elif isinstance(t, Bool):
                tag = BOOL
            elif isinstance(t, Num):
                tag, lo, hi = NUM, (-t.hi if t.lo is None else t.lo), t.hi
        out.append((f.name, f.required, tag, lo, hi, chk))
    return tuple(out)


def _int_bounds(t, d: Dims) -> tuple[int, int]:
    if isinstance(t, Id):
        return (-1 if t.world else 0), d.n - 1
    if isinstance(t, Int):
        return t.lo, t.hi
    if isinstance(t, Tick):
        return t.lo, d.ticks
    return 0, SEQ_MAX
