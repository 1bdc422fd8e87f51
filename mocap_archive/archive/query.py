"""A small, safe where-expression language over index columns, compiled to pyarrow.compute.

Grammar (keywords in any case; strings in single or double quotes; nothing is ever eval'd)::

    expr    := and_ ("or" and_)*
    and_    := not_ ("and" not_)*
    not_    := "not" not_ | compare
    compare := sum [ ("=" | "==" | "!=" | "<>" | "<" | "<=" | ">" | ">=") sum
                   | ["not"] "like" STRING            (SQL LIKE: % any run, _ one char)
                   | ["not"] "in" "(" literal ("," literal)* ")"
                   | "is" ["not"] "null" ]
    sum     := term (("+" | "-") term)*
    term    := unary (("*" | "/") unary)*             ("/" always divides as floats)
    unary   := "-" unary | atom
    atom    := NUMBER | STRING | "true" | "false" | COLUMN | FUNC "(" sum "," STRING ")" | "(" expr ")"
    FUNC    := startswith | endswith | contains

``=`` is a synonym of ``==`` (as in SQL). ``fps`` is the nominal frame rate (120 for a file
written ``Frame Time: 0.00833333``, see ``index.nominal_fps``), so ``fps == 120`` matches those
files; the exact rate is ``fps_exact`` (``1 / frame_time``), and ``frame_time`` the seconds.
``alias_of is null`` selects the stored clips (an alias shares a stored clip's bytes).

Examples: ``frames > 1000 and fps == 120``, ``clip_id LIKE 'cmu/%'``,
``startswith(source_path, '/data/run') or bvh_bytes / coded_bytes < 10``.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Sequence

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as ds

from mocap_archive.errors import SettingsError

__all__ = ["QuerySyntaxError", "parse_where", "filter_table"]


class QuerySyntaxError(SettingsError):
    """A where-expression that does not parse, names an unknown column or mixes types."""


_TOKEN = re.compile(
    r"""\s*(?:
        (?P<number>\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?)
      | (?P<string>'(?:[^']|'')*'|"(?:[^"]|"")*")
      | (?P<name>[A-Za-z_][A-Za-z0-9_]*)
      | (?P<op><=|>=|==|!=|<>|[=<>(),+\-*/])
    )""",
    re.VERBOSE,
)
_COMPARE = {
    "=": pc.equal,
    "==": pc.equal,
    "!=": pc.not_equal,
    "<>": pc.not_equal,
    "<": pc.less,
    "<=": pc.less_equal,
    ">": pc.greater,
    ">=": pc.greater_equal,
}
_ARITH = {"+": pc.add, "-": pc.subtract, "*": pc.multiply}
_FUNCS: dict[str, Callable[[pc.Expression, str], pc.Expression]] = {
    "startswith": lambda e, s: pc.starts_with(e, pattern=s),
    "endswith": lambda e, s: pc.ends_with(e, pattern=s),
    "contains": lambda e, s: pc.match_substring(e, pattern=s),
}
_KEYWORDS = {"and", "or", "not", "like", "in", "is", "null", "true", "false"}


def _tokenize(text: str) -> list[tuple[str, str, int]]:
    tokens, pos = [], 0
    while pos < len(text):
        if text[pos:].strip() == "":
            break
        m = _TOKEN.match(text, pos)
        if m is None:
            raise QuerySyntaxError(f"unexpected character {text[pos:].lstrip()[:1]!r} at {pos} in {text!r}")
        kind = m.lastgroup
        value = m.group(kind)
        if kind == "name" and value.lower() in _KEYWORDS:
            kind, value = "keyword", value.lower()
        tokens.append((kind, value, m.start(m.lastgroup)))
        pos = m.end()
    return tokens


class _Parser:
    def __init__(self, text: str, columns: Sequence[str]) -> None:
        self.text = text
        self.columns = set(columns)
        self.tokens = _tokenize(text)
        self.i = 0

    # -- token helpers
    def _peek(self) -> tuple[str, str, int] | None:
        return self.tokens[self.i] if self.i < len(self.tokens) else None

    def _accept(self, kind: str, *values: str) -> str | None:
        tok = self._peek()
        if tok and tok[0] == kind and (not values or tok[1] in values):
            self.i += 1
            return tok[1]
        return None

    def _expect(self, kind: str, *values: str) -> str:
        got = self._accept(kind, *values)
        if got is None:
            want = " or ".join(repr(v) for v in values) if values else kind
            raise self._error(f"expected {want}")
        return got

    def _error(self, what: str) -> QuerySyntaxError:
        tok = self._peek()
        where = f"at {tok[1]!r} (position {tok[2]})" if tok else "at the end"
        return QuerySyntaxError(f"{what} {where} in {self.text!r}")

    # -- grammar
    def parse(self) -> pc.Expression:
        if not self.tokens:
            raise QuerySyntaxError("empty where-expression")
        expr = self._or()
        if self._peek() is not None:
            raise self._error("unexpected token")
        return expr

    def _or(self) -> pc.Expression:
        expr = self._and()
        while self._accept("keyword", "or"):
            expr = expr | self._and()
        return expr

    def _and(self) -> pc.Expression:
        expr = self._not()
        while self._accept("keyword", "and"):
            expr = expr & self._not()
        return expr

    def _not(self) -> pc.Expression:
        if self._accept("keyword", "not"):
            return ~self._not()
        return self._compare()

    def _compare(self) -> pc.Expression:
        left = self._sum()
        op = self._accept("op", *_COMPARE)
        if op:
            return _COMPARE[op](left, self._sum())
        if self._accept("keyword", "is"):
            negate = bool(self._accept("keyword", "not"))
            self._expect("keyword", "null")
            return ~pc.is_null(left) if negate else pc.is_null(left)
        negate = bool(self._accept("keyword", "not"))
        if self._accept("keyword", "like"):
            expr = pc.match_like(left, pattern=self._string())
        elif self._accept("keyword", "in"):
            self._expect("op", "(")
            values = [self._literal()]
            while self._accept("op", ","):
                values.append(self._literal())
            self._expect("op", ")")
            expr = pc.is_in(left, value_set=pa.array(values))
        elif negate:
            raise self._error("expected LIKE or IN after NOT")
        else:
            return left
        return ~expr if negate else expr

    def _sum(self) -> pc.Expression:
        expr = self._term()
        while (op := self._accept("op", "+", "-")) is not None:
            expr = _ARITH[op](expr, self._term())
        return expr

    def _term(self) -> pc.Expression:
        expr = self._unary()
        while (op := self._accept("op", "*", "/")) is not None:
            right = self._unary()
            if op == "/":
                expr = pc.divide(expr.cast(pa.float64()), right.cast(pa.float64()))
            else:
                expr = _ARITH[op](expr, right)
        return expr

    def _unary(self) -> pc.Expression:
        if self._accept("op", "-"):
            return pc.negate(self._unary())
        return self._atom()

    def _atom(self) -> pc.Expression:
        if self._accept("op", "("):
            expr = self._or()
            self._expect("op", ")")
            return expr
        tok = self._peek()
        if tok and tok[0] == "name":
            self.i += 1
            name = tok[1]
            if self._accept("op", "("):
                func = _FUNCS.get(name.lower())
                if func is None:
                    raise QuerySyntaxError(f"unknown function {name!r}; known: {sorted(_FUNCS)}")
                arg = self._sum()
                self._expect("op", ",")
                pattern = self._string()
                self._expect("op", ")")
                return func(arg, pattern)
            if name not in self.columns:
                raise QuerySyntaxError(f"unknown column {name!r}; columns: {', '.join(sorted(self.columns))}")
            return pc.field(name)
        return pc.scalar(self._literal())

    def _literal(self) -> str | int | float | bool:
        tok = self._peek()
        if tok is None:
            raise self._error("expected a value")
        kind, value, _ = tok
        if kind == "number":
            self.i += 1
            return float(value) if any(c in value for c in ".eE") else int(value)
        if kind == "string":
            self.i += 1
            return value[1:-1].replace(value[0] * 2, value[0])
        if kind == "keyword" and value in ("true", "false"):
            self.i += 1
            return value == "true"
        if kind == "op" and value == "-":
            self.i += 1
            number = self._literal()
            if isinstance(number, (str, bool)):
                raise self._error("expected a number after '-'")
            return -number
        raise self._error("expected a value")

    def _string(self) -> str:
        tok = self._peek()
        if tok is None or tok[0] != "string":
            raise self._error("expected a quoted string")
        return self._literal()  # type: ignore[return-value]


def parse_where(text: str, columns: Sequence[str]) -> pc.Expression:
    """Compile a where-expression over ``columns`` into a pyarrow compute expression."""
    return _Parser(text, columns).parse()


def filter_table(table: pa.Table, where: str | None) -> pa.Table:
    """Rows of ``table`` where the expression holds (null counts as false)."""
    if where is None or not where.strip():
        return table
    expr = parse_where(where, table.column_names)
    try:
        # a threadless scan: Table.filter starts Arrow's CPU pool, whose workers, alive at the
        # exit of a short command, can abort it ("terminate called without an active exception")
        return ds.dataset(table).to_table(filter=expr, use_threads=False)
    except (pa.ArrowInvalid, pa.ArrowNotImplementedError, pa.ArrowTypeError) as exc:
        raise QuerySyntaxError(f"cannot evaluate {where!r}: {exc}") from None
