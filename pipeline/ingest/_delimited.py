"""The one parser core for delimited text files (controller logs and oscilloscope CSVs).

What every format shares lives here: the UTF-8 BOM, CRLF or LF line ends, ``#`` comment lines,
blank lines, separator (``,`` ``;`` tab) and decimal mark (``.`` ``,``) sniffing, trailing empty
columns, 1-based line numbers, and the number conversion itself.

Numbers are converted by ``pyarrow.csv`` (C++, multi-threaded, correctly rounded, so a value is
the float64 nearest to its text, exactly as Python's ``float`` gives it). When that fast path
fails, a line-by-line diagnostic pass over the same block finds the first bad line and says what
was expected there; it is never used to produce values, so the two paths cannot disagree about a
file that parses.
"""

from __future__ import annotations

import codecs
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.csv as pacsv

from pipeline.errors import FormatError
from pipeline.ingest.model import ScopeChannel

BOM = b"\xef\xbb\xbf"
#: Byte-order marks told apart by ``encoding = "auto"`` (UTF-32 before UTF-16: its LE mark starts
#: with UTF-16's).
_BOMS = ((codecs.BOM_UTF32_LE, "utf-32"), (codecs.BOM_UTF32_BE, "utf-32"),
         (codecs.BOM_UTF16_LE, "utf-16"), (codecs.BOM_UTF16_BE, "utf-16"))
#: Longest line a text table may have, bytes: a row of a log or capture is well under 1 kB, so a
#: longer line is not a table (a binary file, or a file whose line ends were lost).
MAX_LINE_BYTES = 1 << 20
#: What ``encoding = "auto"`` falls back to when a file without byte-order mark is not UTF-8:
#: the code page of Excel's "CSV" in Brazil and western Europe.
FALLBACK_ENCODING = "cp1252"
SEPARATORS = ("\t", ";", ",")  # sniffing preference: a tab or ';' file may hold ',' decimals
DECIMALS = (".", ",")
_SEP_NAMES = {"\t": "tab", ";": "';'", ",": "','"}
_SNIFF_LINES = 50
#: Smallest block (bytes) that pyarrow parses with its thread pool: below it, handing work to
#: threads costs more than the parse (a 5 kB log: 2 ms single-threaded, up to 30 ms threaded on
#: a busy machine).
_THREADS_FROM = 1 << 20
_NON_BLANK = re.compile(rb"\S")


def sep_name(sep: str) -> str:
    """Human name of a separator for messages (``tab``, ``';'``)."""
    return _SEP_NAMES.get(sep, repr(sep))


def excerpt(text: str, limit: int = 60) -> str:
    """``repr`` of at most ``limit`` characters of ``text`` (quoted file content in messages)."""
    return repr(text) if len(text) <= limit else f"{text[:limit]!r}... ({len(text)} characters)"


def _too_long(n_bytes: int) -> str:
    return (f"line of {n_bytes} bytes or more; expected a text table with one row per line "
            f"(at most {MAX_LINE_BYTES} bytes a line): a binary file, or line ends lost?")


def decode_text(path: Path, raw: bytes, encoding: str = "auto") -> tuple[bytes, list[str]]:
    """Return the text of a file as UTF-8 bytes (no byte-order mark) and notes on how it was read.

    Parameters
    ----------
    path : Path
        For messages.
    raw : bytes
        The file's bytes.
    encoding : str
        ``"auto"``: UTF-8 with or without byte-order mark, UTF-16 or UTF-32 by their byte-order
        mark, else :data:`FALLBACK_ENCODING` (Windows-1252), which adds a note. Any other value
        is a Python codec name (``"latin-1"``, ``"utf-16-le"``), used as given.

    Returns
    -------
    data : bytes
        UTF-8.
    notes : list of str
        ``file: message`` lines for an info event (the fallback encoding used).

    Raises
    ------
    FormatError
        The bytes are not text in ``encoding`` (naming the line of the first bad byte).
    """
    if encoding != "auto":
        try:
            codec = codecs.lookup(encoding).name
        except LookupError:
            raise ValueError(f"encoding must be 'auto' or a Python codec name, got {encoding!r}") from None
        if codec == "utf-8" and raw.startswith(BOM):
            raw = raw[len(BOM):]
        if codec == "utf-8":
            _check_utf8(path, raw, f"encoding {encoding!r} (from [log_format])")
            return raw, []
        return _transcode(path, raw, encoding, "from [log_format]"), []
    if raw.startswith(BOM):
        raw = raw[len(BOM):]
        _check_utf8(path, raw, "UTF-8 (it starts with a UTF-8 byte-order mark)")
        return raw, []
    for mark, codec in _BOMS:
        if raw.startswith(mark):
            return _transcode(path, raw, codec, "by its byte-order mark"), []
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        data = _transcode(path, raw, FALLBACK_ENCODING, "the file is not UTF-8")
        line = raw.count(b"\n", 0, exc.start) + 1
        return data, [f"{path}:{line}: not UTF-8 (byte 0x{raw[exc.start]:02x}); read as "
                      f"{FALLBACK_ENCODING} (Windows-1252). Set [log_format].encoding to say so"]
    return raw, []


def _check_utf8(path: Path, raw: bytes, what: str) -> None:
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(path, raw.count(b"\n", 0, exc.start) + 1,
                          f"byte 0x{raw[exc.start]:02x} is not UTF-8; expected {what}") from None


def _transcode(path: Path, raw: bytes, codec: str, why: str) -> bytes:
    """``raw`` decoded with ``codec`` and encoded as UTF-8 (a leading byte-order mark dropped)."""
    try:
        text = raw.decode(codec)
    except UnicodeDecodeError as exc:
        line = raw[:exc.start].decode(codec, errors="replace").count("\n") + 1
        raise FormatError(path, line, f"not {codec} text ({why}): bytes "
                                      f"{raw[exc.start:exc.start + 4].hex(' ')} cannot be decoded; "
                                      "set [log_format].encoding to the file's encoding") from None
    return text.removeprefix("\ufeff").encode("utf-8")


def _line_ends(path: Path, data: bytes) -> bytes:
    """Return ``data`` with LF or CRLF line ends.

    CR-only ends (classic Mac) become LF; a bare CR among LF line ends is an error (readers would
    disagree about where its line ends).
    """
    n_cr = data.count(b"\r")
    if not n_cr or n_cr == data.count(b"\r\n"):
        return data
    if b"\n" not in data:
        return data.replace(b"\r", b"\n")
    bare = re.search(rb"\r(?!\n)", data).start()
    raise FormatError(path, data.count(b"\n", 0, bare) + 1,
                      "a carriage return (\\r) inside the line; expected LF or CRLF line ends")


@dataclass(frozen=True)
class Dialect:
    r"""Separator and decimal mark of a file, and where each came from.

    Attributes
    ----------
    sep : str
        ``","``, ``";"`` or ``"\\t"``.
    decimal : str
        ``"."`` or ``","``.
    origin : str
        ``"sniffed"`` or where an explicit setting came from (``"[log_format]"``), for messages.
    """

    sep: str
    decimal: str
    origin: str = "sniffed"

    def __post_init__(self):
        if self.sep not in SEPARATORS:
            raise ValueError(f"sep must be one of {SEPARATORS}, got {self.sep!r}")
        if self.decimal not in DECIMALS:
            raise ValueError(f"decimal must be one of {DECIMALS}, got {self.decimal!r}")
        if self.sep == self.decimal:
            raise ValueError(f"decimal mark {self.decimal!r} cannot equal the separator")


@dataclass
class TextFile:
    """The bytes of one file (BOM removed) with lazily built indices of its lines.

    Line ``i`` (0-based index) is line ``i + 1`` of the file. Looking at the first lines (header,
    sniffing) indexes only the file's head; the full index (one vectorised pass over the bytes)
    is built only when a reader asks for every row's line number or an error needs it.
    """

    path: Path
    data: bytes
    notes: tuple[str, ...] = ()
    _spans: dict = field(default_factory=dict, repr=False)

    HEAD_BYTES = 1 << 18

    @classmethod
    def open(cls, path, encoding: str = "auto") -> TextFile:
        """Read ``path`` as text in ``encoding`` (see :func:`decode_text`).

        Raises
        ------
        FormatError
            The file cannot be read, is empty, is not text in that encoding, holds binary data
            (a NUL byte), mixes a bare carriage return into LF line ends, or has a line longer
            than :data:`MAX_LINE_BYTES`.
        """
        path = Path(path)
        try:
            raw = path.read_bytes()
        except FileNotFoundError:
            raise FormatError(path, None, "file not found") from None
        except OSError as exc:
            raise FormatError(path, None, f"cannot read: {exc.strerror}") from None
        data, notes = decode_text(path, raw, encoding)
        data = _line_ends(path, data)
        nul = data.find(b"\0")
        if nul >= 0:
            hint = ("; UTF-16 without a byte-order mark? set [log_format].encoding"
                    if data.count(b"\0") * 4 > len(data) else "")
            raise FormatError(path, data.count(b"\n", 0, nul) + 1,
                              f"binary data (a NUL byte); expected a text file{hint}")
        first_end = data.find(b"\n", 0, MAX_LINE_BYTES + 1)
        if first_end < 0 and len(data) > MAX_LINE_BYTES:
            raise FormatError(path, 1, _too_long(MAX_LINE_BYTES + 1))
        if _NON_BLANK.search(data) is None:  # stops at the first non-blank byte
            raise FormatError(path, 1, "empty file; expected a header row and data rows")
        return cls(path, data, notes=tuple(notes))

    def _index(self, full: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Return (starts, ends) of each line, ends excluding CR/LF.

        The head index holds only lines that end inside the first ``HEAD_BYTES`` bytes.
        """
        key = "full" if full or len(self.data) <= self.HEAD_BYTES else "head"
        if key not in self._spans:
            data = self.data
            if key == "head":
                data = data[: data.rfind(b"\n", 0, self.HEAD_BYTES) + 1]
            buf = np.frombuffer(data, dtype=np.uint8)
            nl = np.flatnonzero(buf == 10)
            starts = np.concatenate(([0], nl + 1))
            ends = np.concatenate((nl, [buf.size]))
            if starts[-1] == buf.size:  # ends with a newline: no empty line after it
                starts, ends = starts[:-1], ends[:-1]
            has_cr = (ends > starts) & (buf[np.maximum(ends - 1, 0)] == 13)
            if starts.size and int(np.max(ends - starts)) > MAX_LINE_BYTES:
                longest = int(np.argmax(ends - starts))
                raise FormatError(self.path, longest + 1, _too_long(int(ends[longest] - starts[longest])))
            self._spans[key] = (starts, ends - has_cr)
        return self._spans[key]

    def _for(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        head = self._index(full=False)
        return head if index < head[0].size else self._index()

    @property
    def n_lines(self) -> int:
        return int(self._index()[0].size)

    def line(self, index: int) -> str:
        """Text of line ``index`` (0-based), without its line end."""
        starts, ends = self._for(index)
        return self.data[starts[index]:ends[index]].decode("utf-8", errors="replace")

    def offset(self, index: int) -> int:
        """Byte offset where line ``index`` (0-based) starts (``len(data)`` past the end)."""
        starts, _ = self._for(index)
        return int(starts[index]) if index < starts.size else len(self.data)

    def kinds(self, first: int = 0, full: bool = True, sep: str | None = None) -> np.ndarray:
        """Per line from ``first``: 0 data, 1 blank, 2 ``#`` comment.

        With ``sep``, a line holding nothing but separators and blanks (the empty rows a
        spreadsheet leaves at the end of an export) is blank too.
        """
        starts, ends = self._index(full)
        starts, ends = starts[first:], ends[first:]
        buf = np.frombuffer(self.data, dtype=np.uint8)
        blank = ends == starts
        if sep is not None and starts.size:
            filler = np.frombuffer(f"{sep} \t\r\n".encode(), dtype=np.uint8)
            content = (~np.isin(buf[starts[0]:], filler)).view(np.uint8)
            blank |= np.maximum.reduceat(content, starts - starts[0]) == 0
        first_byte = buf[np.minimum(starts, max(buf.size - 1, 0))]
        comment = ~blank & (first_byte == ord("#"))
        return blank.astype(np.int8) + 2 * comment.astype(np.int8)

    def header_lines(self, limit: int = 1) -> list[int]:
        """Return the first ``limit`` content lines' indices (at least one, else a FormatError)."""
        content = self.content_lines(0, limit)
        if not content:
            raise FormatError(self.path, self.n_lines, "only comments and blank lines; expected a "
                                                       "header row and data rows")
        return content

    def content_lines(self, first: int = 0, limit: int | None = None) -> list[int]:
        """Return indices of non-blank, non-comment lines from ``first`` (at most ``limit``)."""
        idx = np.flatnonzero(self.kinds(first, full=False) == 0) + first
        if limit is None or idx.size < limit:
            idx = np.flatnonzero(self.kinds(first) == 0) + first
        return [int(i) for i in (idx if limit is None else idx[:limit])]


def split_fields(line: str, sep: str) -> list[str]:
    """Split a line and strip blanks and double quotes around each field."""
    return [f.strip().strip('"').strip() for f in line.split(sep)]


def strip_trailing_empty(fields: list[str]) -> list[str]:
    """Drop empty fields at the end of a row (spreadsheet exports pad rows with separators)."""
    n = len(fields)
    while n and fields[n - 1] == "":
        n -= 1
    return fields[:n]


_NUMBER = {d: re.compile(rf"^[+-]?(?:\d+(?:{re.escape(d)}\d*)?|{re.escape(d)}\d+)(?:[eE][+-]?\d+)?$")
           for d in DECIMALS}


def is_number(text: str, decimal: str) -> bool:
    """Tell whether ``text`` (stripped) is a decimal number written with ``decimal``."""
    return bool(_NUMBER[decimal].match(text))


def sniff_dialect(src: TextFile, header: int, *, sep: str | None = None,
                  decimal: str | None = None, origin: str = "[log_format]") -> Dialect:
    """Choose separator and decimal mark from the header line and the first data lines.

    The separator is the first of tab, ``;``, ``,`` that splits the header and most of the first
    data lines into at least two fields each. The decimal mark is ``.`` with a ``,`` separator;
    otherwise it is the mark that numeric-looking cells use (``.`` when no cell has a fraction).
    An explicit ``sep`` or ``decimal`` is checked, not trusted: a setting that contradicts the
    file raises a FormatError saying what the file looks like instead.

    Parameters
    ----------
    src : TextFile
    header : int
        0-based index of the header line (or first line, for files without one).
    sep, decimal : str or None
        Explicit settings, or None to sniff.
    origin : str
        Where explicit settings came from, quoted in messages.
    """
    lines = [src.line(i) for i in src.content_lines(header, _SNIFF_LINES)]
    line_no = header + 1

    def splits(s: str) -> bool:
        # The header and most data lines must split; a bad row (say a truncated last one, which
        # in a short file is among these lines) is left for read_block to report at its line.
        ok = [len(strip_trailing_empty(split_fields(ln, s))) >= 2 for ln in lines]
        return ok[0] and (len(ok) == 1 or 2 * sum(ok[1:]) > len(ok) - 1)

    sniffed_sep = next((s for s in SEPARATORS if splits(s)), None)
    if sep is None:
        if sniffed_sep is None:
            raise FormatError(src.path, line_no, "cannot tell the separator: expected ',', ';' or "
                                                 f"tab between at least two columns, got {excerpt(lines[0])}")
        sep, sep_origin = sniffed_sep, "sniffed"
    else:
        sep_origin = origin
        if not splits(sep):
            hint = f"; the file looks {sep_name(sniffed_sep)}-separated" if sniffed_sep else ""
            raise FormatError(src.path, line_no, f"separator {sep_name(sep)} (from {origin}) does not "
                                                 f"split this line into columns{hint}: {excerpt(lines[0])}")
    cells = [c for ln in lines[1:] for c in split_fields(ln, sep)]
    uses = {d for d in DECIMALS if d != sep and any(d in c and is_number(c, d) for c in cells)}
    if decimal is None:
        if len(uses) > 1:
            raise FormatError(src.path, line_no + 1, "numbers use both '.' and ',' as decimal mark; "
                                                     "set [log_format].decimal")
        decimal = uses.pop() if uses else "."
        dec_origin = "sniffed"
    else:
        dec_origin = origin
        if decimal == sep:
            raise FormatError(src.path, line_no, f"decimal mark {decimal!r} (from {origin}) cannot be "
                                                 f"the separator {sep_name(sep)} as well")
        if uses and decimal not in uses:
            other = uses.pop()
            raise FormatError(src.path, line_no + 1, f"decimal mark {decimal!r} (from {origin}) does not "
                                                     f"match the file, whose numbers use {other!r}")
    origin_text = "sniffed" if sep_origin == dec_origin == "sniffed" else origin
    return Dialect(sep, decimal, origin_text)


def header_fields(src: TextFile, header: int) -> tuple[Dialect, list[str], int]:
    """Dialect of an oscilloscope table sniffed at its header line, and that line's fields.

    Returns
    -------
    dialect : Dialect
        Sniffed from the header and the first data lines (the instrument's own file: no settings).
    named : list of str
        The header's fields without the empty ones a trailing separator leaves.
    n_fields : int
        Number of fields including those empty ones (what :func:`padded_names` fills up to).
    """
    dialect = sniff_dialect(src, header, origin="the file")
    fields = split_fields(src.line(header), dialect.sep)
    return dialect, strip_trailing_empty(fields), len(fields)


def padded_names(names: list[str], n_fields: int) -> list[str]:
    """``names`` followed by placeholders (``_empty5``...) up to one name per field of a row."""
    return list(names) + [f"_empty{i}" for i in range(len(names), n_fields)]


class Block:
    """A parsed run of data rows.

    Attributes
    ----------
    columns : dict of str to ndarray
        float64 arrays for the numeric columns, object arrays of str for the text columns.
    n_rows : int
    line : ndarray of int or None
        1-based line number of each row, when asked for (``with_lines``).
    """

    def __init__(self, src: TextFile, first: int, sep: str, columns: dict, n_rows: int,
                 with_lines: bool):
        self._src, self._first, self._sep = src, first, sep
        self.columns = columns
        self.n_rows = int(n_rows)
        self._lines = None
        self.line = self._row_lines() if with_lines else None

    def _row_lines(self) -> np.ndarray:
        if self._lines is None:
            kinds = self._src.kinds(self._first, sep=self._sep)
            self._lines = (np.flatnonzero(kinds == 0) + self._first + 1).astype(np.int64)
            if self._lines.size != self.n_rows:  # the row/line bookkeeping must agree
                raise AssertionError(f"{self._src.path}: {self._lines.size} data lines for "
                                     f"{self.n_rows} parsed rows")
        return self._lines

    def row_line(self, row: int) -> int:
        """1-based file line of data row ``row`` (0-based)."""
        return int(self._row_lines()[row])


def read_block(src: TextFile, first: int, names: list[str], dialect: Dialect, *,
               numeric: list[str], text: tuple[str, ...] = (), with_lines: bool = False,
               expect: str = "", limits: dict[str, tuple[float, str]] | None = None) -> Block:
    """Convert every data row from line index ``first`` to the end of the file.

    Blank lines, ``#`` comment lines and lines of nothing but separators are skipped (they are
    not data rows); every other line must have exactly ``len(names)`` fields, and the
    ``numeric`` ones must be finite numbers.

    Parameters
    ----------
    src : TextFile
    first : int
        0-based index of the first line after the header.
    names : list of str
        One unique name per field of a row (trailing empty columns included).
    dialect : Dialect
    numeric : list of str
        Names converted to float64.
    text : tuple of str
        Names kept as text.
    with_lines : bool
        Also return the 1-based line of each row.
    expect : str
        How the rows should look, for error messages (``"t_s;angle_deg;command_vpp"``).
    limits : dict of str to (float, str), optional
        Per numeric name, the largest magnitude a value may have and its unit, for messages
        (``{"t_s": (86400.0, "s")}``): a larger value is an error at its line.

    Raises
    ------
    FormatError
        At the first bad line: wrong number of fields, or a cell that is not a number.
    """
    offset = src.offset(first) if first > 0 else 0
    if _NON_BLANK.search(src.data, offset) is None:  # header only: pyarrow calls it an empty file
        columns = {n: np.empty(0) for n in numeric} | {n: np.empty(0, dtype=object) for n in text}
        return Block(src, first, dialect.sep, columns, 0, with_lines)
    types = {n: pa.float64() for n in numeric} | {n: pa.string() for n in text}
    options = dict(
        read_options=pacsv.ReadOptions(column_names=names, block_size=1 << 22,
                                       use_threads=len(src.data) - offset > _THREADS_FROM),
        parse_options=pacsv.ParseOptions(delimiter=dialect.sep, newlines_in_values=False,
                                         ignore_empty_lines=True),
        convert_options=pacsv.ConvertOptions(
            column_types=types, include_columns=list(numeric) + list(text),
            decimal_point=dialect.decimal, null_values=[], strings_can_be_null=False,
            quoted_strings_can_be_null=False),
    )
    # Comment and separator-only lines are not rows. A one-byte search (memchr speed) tells
    # whether a file may hold comments; separator-only lines make the fast path fail (empty
    # numeric cells), so they are looked for only then. Either way those lines are cut out with
    # one vectorised mask and the block is parsed again; only a second failure is diagnosed.
    kinds = None
    if src.data.find(b"#", offset) >= 0:
        kinds = src.kinds(first, sep=dialect.sep)
    buf = _without_skipped(src, first, kinds) if kinds is not None and kinds.any() else \
        pa.py_buffer(src.data).slice(offset)
    try:
        table = pacsv.read_csv(pa.BufferReader(buf), **options)
    except (pa.ArrowInvalid, pa.ArrowTypeError):
        table = None
        if kinds is None:
            kinds = src.kinds(first, sep=dialect.sep)
            if (kinds != 0).any():
                try:
                    table = pacsv.read_csv(pa.BufferReader(_without_skipped(src, first, kinds)), **options)
                except (pa.ArrowInvalid, pa.ArrowTypeError):
                    table = None
        if table is None:
            _diagnose(src, first, names, dialect, numeric, kinds, expect)
            raise FormatError(src.path, first + 1, "unreadable table from this line on") from None
    except pa.ArrowException as exc:
        raise FormatError(src.path, first + 1, f"unreadable table from this line on "
                                               f"({excerpt(str(exc), 120)})") from None
    columns = {n: table.column(n).to_numpy() for n in numeric}
    columns |= {n: np.asarray(table.column(n).to_pylist(), dtype=object) for n in text}
    block = Block(src, first, dialect.sep, columns, table.num_rows, with_lines)
    for n in numeric:
        bad = np.flatnonzero(~np.isfinite(columns[n]))
        if bad.size:
            line = block.row_line(int(bad[0]))
            cell = split_fields(src.line(line - 1), dialect.sep)[names.index(n)]
            raise FormatError(src.path, line, f"column {excerpt(n)}: {excerpt(cell)} is not a finite number")
    for n, (limit, unit) in (limits or {}).items():
        check_limit(src, block.row_line, n, columns[n], limit, unit)
    return block


def check_limit(src: TextFile, row_line, name: str, values: np.ndarray, limit: float,
                unit: str) -> None:
    """Raise a FormatError at the first row whose ``|value|`` exceeds ``limit``.

    Parameters
    ----------
    src : TextFile
    row_line : callable(int) -> int
        1-based file line of a row.
    name : str
        The column, for the message.
    values : ndarray
    limit : float
        Largest magnitude allowed, in ``unit``.
    unit : str
    """
    bad = np.flatnonzero(~(np.abs(values) <= limit))
    if bad.size:
        row = int(bad[0])
        raise FormatError(src.path, row_line(row), f"column {excerpt(name)}: {float(values[row])!r} "
                          f"{unit} is outside +-{limit:g} {unit}; expected a plausible value")


def _without_skipped(src: TextFile, first: int, kinds: np.ndarray) -> bytes:
    """Return the block from line ``first`` without its blank, comment and separator-only lines."""
    starts, _ = src._index()
    skipped = np.flatnonzero(kinds != 0) + first
    line_end = np.concatenate((starts[1:], [len(src.data)]))  # next line start: drops the newline
    delta = np.zeros(len(src.data) + 1, dtype=np.int32)
    np.add.at(delta, starts[skipped], 1)
    np.add.at(delta, line_end[skipped], -1)
    keep = np.cumsum(delta)[:-1] == 0
    keep[: src.offset(first)] = False
    return np.frombuffer(src.data, dtype=np.uint8)[keep].tobytes()


def _diagnose(src: TextFile, first: int, names: list[str], dialect: Dialect, numeric: list[str],
              kinds: np.ndarray, expect: str) -> None:
    """Find the first line the fast path rejected and raise a FormatError naming it."""
    _diagnose_fields(src, first, names, dialect, numeric, kinds, expect)
    # Every row splits and converts here, so the fast path tripped on CSV quoting, which it
    # reads and this pass does not (a quoted separator, an unclosed quote).
    for i in np.flatnonzero(kinds == 0) + first:
        if '"' in src.line(int(i)):
            raise FormatError(src.path, int(i) + 1, "a double quote the table cannot be read "
                                                    "with; expected numbers and separators")


def _diagnose_fields(src: TextFile, first: int, names: list[str], dialect: Dialect,
                     numeric: list[str], kinds: np.ndarray, expect: str) -> None:
    n_fields = len(names)
    index = {n: names.index(n) for n in numeric}
    shape = f" like {excerpt(expect, 80)}" if expect else ""
    for i in np.flatnonzero(kinds == 0) + first:
        i = int(i)
        text = src.line(i)
        fields = split_fields(text, dialect.sep)
        if len(fields) != n_fields:
            what = "truncated row? " if len(fields) < n_fields else ""
            raise FormatError(src.path, i + 1, f"{what}expected {n_fields} fields separated by "
                                               f"{sep_name(dialect.sep)}{shape}, got {len(fields)}")
        for name, j in index.items():
            cell = fields[j]
            if not is_number(cell, dialect.decimal):
                other = next((d for d in DECIMALS if d != dialect.decimal and d != dialect.sep), None)
                hint = ""
                if other and is_number(cell, other):
                    hint = (f" with decimal mark {dialect.decimal!r} ({dialect.origin}); the cell "
                            f"uses {other!r}")
                shown = "empty cell" if cell == "" else excerpt(cell)
                raise FormatError(src.path, i + 1, f"column {excerpt(name)}: {shown} is not a number"
                                                   f"{hint}; expected a number in every "
                                                   f"{excerpt(name)} cell")


def scope_channel(name: str, unit: str, samples: np.ndarray, peak_detect: bool) -> ScopeChannel:
    """One channel of a capture; a peak-detect one gets the per-timestamp (min, max) of its pairs.

    Parameters
    ----------
    name, unit : str
    samples : ndarray of shape (n_times,) or, peak-detect, (2 * n_times,)
        Values in file order; with ``peak_detect`` each consecutive pair belongs to one
        timestamp, in either order.
    peak_detect : bool
    """
    if peak_detect:
        first, second = samples[0::2], samples[1::2]
        vmin, vmax = np.minimum(first, second), np.maximum(first, second)
    else:
        vmin = vmax = samples
    return ScopeChannel(name=name, unit=unit, samples=samples, vmin=vmin, vmax=vmax)
