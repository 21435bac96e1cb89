"""A minimal XDF 1.0 writer for the tests (what LabRecorder writes, without the boundary chunks).

The format (https://github.com/sccn/xdf/wiki/Specifications), all numbers little-endian:

* the file starts with the magic bytes ``XDF:``, then a sequence of *chunks*;
* a chunk is ``[NumLengthBytes: uint8, 1, 4 or 8][Length: that many bytes, unsigned][Tag: uint16]
  [Content]``, where ``Length`` counts the tag and the content;
* tags: 1 FileHeader, 2 StreamHeader, 3 Samples, 4 ClockOffset, 5 Boundary, 6 StreamFooter; the
  content of tags 2, 3, 4 and 6 starts with the ``StreamId`` (uint32);
* **FileHeader** (tag 1): XML ``<info><version>1.0</version>...</info>``;
* **StreamHeader** (tag 2): XML ``<info>`` with ``name``, ``type``, ``channel_count``,
  ``nominal_srate`` (0 for irregular streams), ``channel_format`` (``float32``, ``double64``,
  ``string``, ``int32``, ...), ``created_at`` and ``desc``; per the XDF meta-data conventions
  ``desc/channels/channel`` lists each channel's ``label``, ``unit`` and ``type``;
* **Samples** (tag 3): ``[NumSampleBytes: uint8][NumSamples: that many bytes]`` then per sample
  ``[TimeStampBytes: uint8, 0 or 8][TimeStamp: double, if 8][values]``; a numeric value is the
  channel format's little-endian bytes, a string value ``[NumLengthBytes][Length][UTF-8 bytes]``;
  a sample without a time stamp has the previous one plus ``1 / nominal_srate`` (this writer
  always writes the stamp);
* **ClockOffset** (tag 4): ``[CollectionTime: double][OffsetValue: double]``: at
  ``CollectionTime`` (on the stream's clock) the recorder's clock was the stream's plus
  ``OffsetValue``; a reader adds the (fitted) offset to the stream's time stamps;
* **StreamFooter** (tag 6): XML ``<info>`` with ``first_timestamp``, ``last_timestamp``,
  ``sample_count`` and ``clock_offsets``.

:func:`write_xdf` writes one file header, every stream's header, the samples in chunks of
``chunk_samples`` (streams interleaved chunk by chunk, as a recorder does), each stream's clock
offsets and its footer.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence
from xml.sax.saxutils import escape

import numpy as np

_FORMATS = {"float32": "<f4", "double64": "<f8", "int8": "<i1", "int16": "<i2", "int32": "<i4", "int64": "<i8"}


@dataclass
class XdfStream:
    """One stream to write.

    Attributes
    ----------
    name, type : str
        The stream's name and content type (``EEG``, ``Mocap``, ``Markers``, ...).
    nominal_srate : float
        Declared rate [Hz]; 0 for an irregular stream.
    channel_format : str
        ``double64``, ``float32``, ``int*`` or ``string``.
    labels, units : sequence of str
        One per channel (``desc/channels/channel/label`` and ``unit``).
    time_stamps : ndarray, shape (n,)
        On the stream's own clock [s].
    values : ndarray, shape (n, channels), or list of list of str
    clock_offsets : list of (float, float)
        ``(collection_time_s, offset_s)`` pairs.
    """

    name: str
    type: str
    nominal_srate: float
    channel_format: str
    labels: Sequence[str]
    units: Sequence[str]
    time_stamps: np.ndarray
    values: np.ndarray | list
    clock_offsets: list[tuple[float, float]] = field(default_factory=list)


def _chunk(tag: int, content: bytes) -> bytes:
    length = len(content) + 2
    if length < 256:
        head = struct.pack("<BB", 1, length)
    elif length < 2 ** 32:
        head = struct.pack("<BI", 4, length)
    else:  # pragma: no cover - not reached by the tests
        head = struct.pack("<BQ", 8, length)
    return head + struct.pack("<H", tag) + content


def _varlen(n: int) -> bytes:
    return struct.pack("<BB", 1, n) if n < 256 else struct.pack("<BI", 4, n)


def _header_xml(s: XdfStream) -> str:
    chans = "".join(f"<channel><label>{escape(lab)}</label><unit>{escape(unit)}</unit><type>{escape(s.type)}</type>"
                    f"</channel>" for lab, unit in zip(s.labels, s.units))
    return (f'<?xml version="1.0"?><info><name>{escape(s.name)}</name><type>{escape(s.type)}</type>'
            f"<channel_count>{len(s.labels)}</channel_count><nominal_srate>{s.nominal_srate!r}</nominal_srate>"
            f"<channel_format>{s.channel_format}</channel_format><source_id>{escape(s.name)}-test</source_id>"
            f"<version>1.1</version><created_at>0</created_at><uid>{escape(s.name)}</uid>"
            f"<desc><channels>{chans}</channels></desc></info>")


def _samples(sid: int, s: XdfStream, lo: int, hi: int) -> bytes:
    out = [struct.pack("<I", sid), _varlen(hi - lo)]
    for k in range(lo, hi):
        out.append(struct.pack("<Bd", 8, float(s.time_stamps[k])))
        if s.channel_format == "string":
            for text in s.values[k]:
                raw = str(text).encode("utf-8")
                out.append(_varlen(len(raw)) + raw)
        else:
            out.append(np.asarray(s.values[k], dtype=_FORMATS[s.channel_format]).tobytes())
    return b"".join(out)


def _footer_xml(s: XdfStream) -> str:
    offsets = "".join(f"<offset><time>{t!r}</time><value>{v!r}</value></offset>" for t, v in s.clock_offsets)
    n = len(s.time_stamps)
    first = float(s.time_stamps[0]) if n else 0.0
    last = float(s.time_stamps[-1]) if n else 0.0
    return (f'<?xml version="1.0"?><info><first_timestamp>{first!r}</first_timestamp><last_timestamp>{last!r}'
            f"</last_timestamp><sample_count>{n}</sample_count><clock_offsets>{offsets}</clock_offsets></info>")


def write_xdf(path: str | Path, streams: Sequence[XdfStream], *, chunk_samples: int = 500) -> Path:
    """Write ``streams`` to an XDF file (see the module docstring); stream ids are 1, 2, ..."""
    parts = [b"XDF:", _chunk(1, b'<?xml version="1.0"?><info><version>1.0</version></info>')]
    for sid, s in enumerate(streams, start=1):
        parts.append(_chunk(2, struct.pack("<I", sid) + _header_xml(s).encode("utf-8")))
    longest = max(len(s.time_stamps) for s in streams)
    for lo in range(0, longest, chunk_samples):
        for sid, s in enumerate(streams, start=1):
            if lo < len(s.time_stamps):
                parts.append(_chunk(3, _samples(sid, s, lo, min(lo + chunk_samples, len(s.time_stamps)))))
    for sid, s in enumerate(streams, start=1):
        for t, v in s.clock_offsets:
            parts.append(_chunk(4, struct.pack("<Idd", sid, t, v)))
        parts.append(_chunk(6, struct.pack("<I", sid) + _footer_xml(s).encode("utf-8")))
    path = Path(path)
    path.write_bytes(b"".join(parts))
    return path
