"""Loading and checking the EthernetKRL XML file (``XML_Kuka_MSR.xml``).

On the robot, ``MM_Init_Socket(XML_Name, ...)`` names an EthernetKRL configuration
file: where the Mech-Metrics server is (``<EXTERNAL><IP>``/``<PORT>``), the flags the
channel drives (``<ALIVE Set_Flag>``, the receive element's ``Set_Flag``), the buffer
limits and the end-of-record strings (``EOS``). This module turns such a file into an
immutable :class:`EkiConfig`.

The file is treated as untrusted input:

* at most :data:`MAX_CONFIG_BYTES` are read;
* the bytes must be UTF-8 (ASCII is UTF-8) and free of NUL bytes, so that the byte scan
  below sees the same characters the XML parser does;
* any ``<!DOCTYPE`` or ``<!ENTITY`` is refused before the XML parser sees the data (no
  DTDs, no entities, no network), and again after parsing;
* parsing uses an explicit, hardened :class:`lxml.etree.XMLParser`, never lxml's global
  default parser, which other code may have replaced;
* every problem is a :class:`~mmkuka._errors.ConfigError` whose message names the file,
  the element and the problem, e.g.
  ``XML_Kuka_MSR.xml: <PORT>: '70000' is out of range 1..65534``.

Tag and attribute names are matched case-insensitively, because KUKA's own manual mixes
``<BUFFERING>`` and ``<Buffering>``.

File lookup follows KRL: a bare ``XML_Name`` such as ``"XML_Kuka_MSR"`` (or the same
name with ``.xml``) means the file ``XML_Kuka_MSR.xml``, matched case-sensitively,
searched in an explicit directory, then the current working directory, then (for the
bundled name only) the copy shipped with mmkuka. See :func:`find_config`.
"""

from __future__ import annotations

import contextlib
import ipaddress
import logging
import math
import os
import re
from collections.abc import Callable, Mapping
from importlib import resources
from pathlib import Path, PurePath
from typing import Any

import attrs
from lxml import etree

from mmkuka._errors import ConfigError
from mmkuka._files import read_capped
from mmkuka.protocol._framing import check_eos, parse_eos

__all__ = [
    "DEFAULT_CONFIG_NAME",
    "MAX_CONFIG_BYTES",
    "EkiConfig",
    "ReceiveElement",
    "bundled_config_path",
    "find_config",
    "load_config",
    "parse_config",
]

_log = logging.getLogger("mmkuka.config")

MAX_CONFIG_BYTES = 1 << 20
"""Largest configuration file accepted, in bytes (1 MiB; real files are under 2 KiB)."""

DEFAULT_CONFIG_NAME = "XML_Kuka_MSR"
"""The ``XML_Name`` of the configuration file bundled with mmkuka."""

_BUNDLED_FILENAME = DEFAULT_CONFIG_NAME + ".xml"

_PORT_RANGE = (1, 65534)
_FLAG_RANGE = (1, 4096)
_BUFFSIZE_RANGE = (1, 65534)
_BUFFERING_LIMIT_RANGE = (1, 512)
_SIZE_RANGE = (1, 65534)
# Connect 0 means "the call's deadline alone" (as EKI_Open); Receive is the deadline for
# a reply, and 0 would leave none: no call could use it.
_TIMEOUT_MS_RANGE = (0, 3_600_000)
_RECEIVE_MS_RANGE = (1, 3_600_000)
_DEFAULT_BUFFSIZE = 16384
_DEFAULT_CONNECT_MS = 2000
_DEFAULT_RECEIVE_MS = 5000

_BUFFERING_MODES = frozenset({"FIFO", "LIFO"})

# Matched on raw bytes before lxml runs. A declaration is case-insensitive because XML
# keywords are case-sensitive but a near-miss spelling still signals a hostile or broken
# file; the three kinds of text the scan steps over (comments, CDATA, processing
# instructions) are case-sensitive, exactly what the XML parser takes as text.
_DTD_MARKUP = re.compile(rb"<!--|<!\[CDATA\[|<\?|(?i:<!(?:DOCTYPE|ENTITY))")
_TEXT_ENDS = {b"<!--": b"-->", b"<![CDATA[": b"]]>", b"<?": b"?>"}
_DECIMAL = re.compile(r"-?[0-9]+")  # [0-9] is ASCII only, unlike \d
_MAX_DIGITS = 12  # longer than any in-range value; avoids int() on huge digit strings
_SHOW_MAX = 40


# --------------------------------------------------------------------------- validators

_Validator = Callable[[Any, "attrs.Attribute[Any]", Any], None]


def _where(instance: object, attribute: attrs.Attribute[Any]) -> str:
    return f"{type(instance).__name__}.{attribute.name}"


def _int_range(lo: int, hi: int, *, optional: bool = False) -> _Validator:
    def check(instance: object, attribute: attrs.Attribute[Any], value: Any) -> None:
        if value is None and optional:
            return
        # bool is an int subclass; True as a port or flag number is a bug, not a 1.
        if not isinstance(value, int) or isinstance(value, bool):
            raise TypeError(f"{_where(instance, attribute)}: expected int, got {value!r}")
        if not lo <= value <= hi:
            raise ConfigError(
                f"{_where(instance, attribute)}: {value!r} is out of range {lo}..{hi}"
            )

    return check


def _seconds_in(lo_ms: int, hi_ms: int) -> _Validator:
    lo, hi = lo_ms / 1000, hi_ms / 1000

    def check(instance: object, attribute: attrs.Attribute[Any], value: Any) -> None:
        if not isinstance(value, (int, float)) or isinstance(value, bool):
            raise TypeError(f"{_where(instance, attribute)}: expected float seconds, got {value!r}")
        if not math.isfinite(value) or not lo <= value <= hi:
            raise ConfigError(
                f"{_where(instance, attribute)}: {value!r} is out of range {lo:g}..{hi:g} seconds"
            )

    return check


def _nonempty_str(instance: object, attribute: attrs.Attribute[Any], value: Any) -> None:
    if not isinstance(value, str):
        raise TypeError(f"{_where(instance, attribute)}: expected str, got {value!r}")
    if not value.strip():
        raise ConfigError(f"{_where(instance, attribute)}: must not be empty")


def _str(instance: object, attribute: attrs.Attribute[Any], value: Any) -> None:
    if not isinstance(value, str):
        raise TypeError(f"{_where(instance, attribute)}: expected str, got {value!r}")


_HOST_LABEL = re.compile(r"(?!-)[A-Za-z0-9-]{1,63}(?<!-)\Z")


def _host(instance: object, attribute: attrs.Attribute[Any], value: Any) -> None:
    _nonempty_str(instance, attribute, value)
    try:
        ipaddress.ip_address(value)
        return
    except ValueError:
        pass
    # Otherwise an ASCII DNS name: anything else would fail deep inside the resolver
    # (IDNA errors are not OSError) instead of here with a clear message.
    labels = value[:-1].split(".") if value.endswith(".") else value.split(".")
    if len(value) > 253 or not all(_HOST_LABEL.match(label) for label in labels):
        raise ConfigError(
            f"{_where(instance, attribute)}: {value[:40]!r} is not an IP address or host name "
            "(ASCII letters, digits and '-', labels of 1..63 characters)"
        )


# --------------------------------------------------------------------------- data classes


def _stream_type(instance: object, attribute: attrs.Attribute[Any], value: Any) -> None:
    _nonempty_str(instance, attribute, value)
    if value != "STREAM":
        raise ConfigError(
            f"{_where(instance, attribute)}: {_show(value)} is not supported; mmkuka needs "
            "Type STREAM (records ended by an EOS)"
        )


def _checked_eos(instance: object, attribute: attrs.Attribute[Any], value: Any) -> None:
    try:
        check_eos(value)  # the one set of EOS rules, shared with parse_eos
    except ValueError as exc:
        raise ConfigError(f"{_where(instance, attribute)}: {exc}") from None


@attrs.frozen
class ReceiveElement:
    """The one ``<RECEIVE><RAW><ELEMENT>`` of the file: how replies are framed.

    Attributes:
        tag: The element's ``Tag`` (the name KRL reads it by, e.g. ``"Buffer"``).
        type: The ``Type``, upper-cased (``"STREAM"`` for every usable file).
        set_flag: The ``Set_Flag`` (1..4096) switched on while a complete record waits
            to be read, or ``None`` if the file gives none.
        eos: The end-of-record alternatives in file order; ``EOS="13,10|13|10"`` becomes
            ``(b"\\r\\n", b"\\r", b"\\n")`` (the rules: :func:`mmkuka.protocol.parse_eos`).
    """

    tag: str = attrs.field(validator=_nonempty_str)
    type: str = attrs.field(validator=_stream_type)
    set_flag: int | None = attrs.field(validator=_int_range(*_FLAG_RANGE, optional=True))
    eos: tuple[bytes, ...] = attrs.field(validator=lambda i, a, v: _checked_eos(i, a, v))


@attrs.frozen
class EkiConfig:
    """A checked EthernetKRL channel configuration.

    Every field is validated on construction, so a hand-built instance is checked as
    strictly as a parsed one (value errors raise :class:`~mmkuka._errors.ConfigError`,
    wrong types raise :class:`TypeError`).

    Attributes:
        source: Path of the file it came from, or ``"<bytes>"``.
        name: The file stem, e.g. ``"XML_Kuka_MSR"``.
        ip: The server address. From a file it is always an IP address; after
            :meth:`with_server` it may be a host name such as ``"localhost"``.
        port: The server port (1..65534).
        connect_timeout_s: ``<TIMEOUT Connect>``, converted from ms to seconds.
        receive_timeout_s: ``<TIMEOUT Receive>``, converted from ms to seconds.
        alive_flag: ``<ALIVE Set_Flag>`` (1..4096), ON while connected, or ``None``.
        buffsize_limit: ``<BUFFSIZE Limit>`` (1..65534): the most bytes held without a
            complete record.
        receive: The single STREAM receive element.

    ``<BUFFERING>``, ``<MESSAGES>`` and the element's ``Size`` are checked when the file
    is read (a controller would refuse a malformed one too) but not kept: mmkuka reads
    each record as it arrives (there is no queue to order or bound), shows no pendant
    messages, and frames STREAM records by their EOS alone.
    """

    source: str = attrs.field(validator=_nonempty_str)
    name: str = attrs.field(validator=_nonempty_str)
    ip: str = attrs.field(validator=_host)
    port: int = attrs.field(validator=_int_range(*_PORT_RANGE))
    connect_timeout_s: float = attrs.field(validator=_seconds_in(*_TIMEOUT_MS_RANGE))
    receive_timeout_s: float = attrs.field(validator=_seconds_in(*_RECEIVE_MS_RANGE))
    alive_flag: int | None = attrs.field(validator=_int_range(*_FLAG_RANGE, optional=True))
    buffsize_limit: int = attrs.field(validator=_int_range(*_BUFFSIZE_RANGE))
    receive: ReceiveElement = attrs.field(validator=attrs.validators.instance_of(ReceiveElement))

    @property
    def eos(self) -> tuple[bytes, ...]:
        """The end-of-record alternatives (``receive.eos``), in file order."""
        return self.receive.eos

    @property
    def recv_flag(self) -> int | None:
        """The receive element's ``Set_Flag`` (``receive.set_flag``)."""
        return self.receive.set_flag

    def with_server(self, host: str | None = None, port: int | None = None) -> EkiConfig:
        """Return a copy pointing at another server, e.g. a local emulator.

        Args:
            host: New server host; a host name (``"localhost"``) or an IP address.
                ``None`` keeps the current one.
            port: New server port (1..65534). ``None`` keeps the current one.

        Returns:
            A new :class:`EkiConfig`; this one is unchanged.

        Raises:
            ConfigError: ``host`` is empty or contains whitespace, or ``port`` is out
                of range.
            TypeError: ``host`` is not a str or ``port`` is not an int.
        """
        changes: dict[str, Any] = {}
        if host is not None:
            changes["ip"] = host
        if port is not None:
            changes["port"] = port
        return attrs.evolve(self, **changes)


# --------------------------------------------------------------------------- lookup


def bundled_config_path() -> Path:
    """Return the path of the ``XML_Kuka_MSR.xml`` shipped with mmkuka.

    An installed wheel carries a copy at ``mmkuka/data/XML_Kuka_MSR.xml``; a source or
    editable checkout uses the top-level ``XML_Kuka_MSR.xml`` of the repository, which
    is the single source of both.

    Returns:
        The path. It does not exist only if the installation is broken.
    """
    packaged = resources.files("mmkuka") / "data" / _BUNDLED_FILENAME
    # A zip import yields a non-filesystem Traversable; fall back to the checkout path.
    if isinstance(packaged, Path) and packaged.is_file():
        return packaged
    return Path(__file__).resolve().parent.parent / _BUNDLED_FILENAME


def _has_directory_part(value: str) -> bool:
    seps = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    return any(sep in value for sep in seps)


def _lookup_in(directory: Path, filename: str, label: str) -> tuple[Path | None, str, str]:
    """Look for ``filename`` in ``directory``, comparing names case-sensitively.

    Returns:
        (path or None, description of the place for the error, hint about a name that
        differs only in case or "").
    """
    place = f"{directory / filename} ({label})"
    try:
        entries = os.listdir(directory)
    except OSError as exc:
        return None, f"{place}: {exc.strerror or exc}", ""
    # os.listdir gives the names as stored, so this is case-sensitive even on Windows
    # and macOS, where opening "xml_kuka_msr.xml" would find "XML_Kuka_MSR.xml".
    if filename in entries:
        candidate = directory / filename
        if candidate.is_file():
            return candidate, place, ""
        return None, f"{place}: not a regular file", ""
    near = sorted(e for e in entries if e.lower() == filename.lower())
    hint = f"{directory / near[0]} exists, but XML_Name is case-sensitive" if near else ""
    return None, place, hint


def find_config(
    name_or_path: str | os.PathLike[str],
    *,
    config_dir: str | os.PathLike[str] | None = None,
) -> Path:
    """Find the configuration file that ``MM_Init_Socket`` would load.

    A bare name (no directory part) is an ``XML_Name`` as KRL passes it, without the
    extension: ``"XML_Kuka_MSR"`` means the file ``XML_Kuka_MSR.xml``. The same name
    with its extension (``"XML_Kuka_MSR.xml"``) finds the same file. It is matched
    case-sensitively even on case-insensitive filesystems, and searched in
    ``config_dir`` (if given), then the current working directory, then, only for
    :data:`DEFAULT_CONFIG_NAME`, the copy bundled with mmkuka
    (:func:`bundled_config_path`). A value with a directory part is a path and is used
    as given. The same rules apply to :class:`os.PathLike` values (``Path("./x")`` is
    ``"x"``).

    Args:
        name_or_path: An ``XML_Name`` such as ``"XML_Kuka_MSR"`` (with or without
            ``.xml``), or a path.
        config_dir: A directory searched before the current working directory.

    Returns:
        The path of the file.

    Raises:
        ConfigError: Nothing was found; the message lists every file path tried.
        TypeError: ``name_or_path`` is not a str or a str path.
    """
    value = os.fspath(name_or_path)
    if not isinstance(value, str):
        raise TypeError(f"name_or_path must be str or a str path, got {name_or_path!r}")
    if not value.strip() or "\0" in value:
        raise ConfigError(f"XML_Name {value!r}: not a usable file name")

    if _has_directory_part(value):
        path = Path(value)
        if not path.is_file():
            reason = "is not a regular file" if path.exists() else "does not exist"
            raise ConfigError(f"{path.name}: {path} {reason} (a path is used as given)")
        return path

    # The robot names the file without its extension; the name with it is the same file.
    has_suffix = value.lower().endswith(".xml")
    filename = value if has_suffix else value + ".xml"
    xml_name = value[: -len(".xml")] if has_suffix else value
    places: list[tuple[Path, str]] = []
    if config_dir is not None:
        places.append((Path(os.fspath(config_dir)), "config_dir"))
    with contextlib.suppress(OSError):  # a deleted working directory has nothing to search
        places.append((Path.cwd(), "current directory"))
    if filename == _BUNDLED_FILENAME:
        places.append((bundled_config_path().parent, "bundled with mmkuka"))

    searched: list[str] = []
    hints: list[str] = []
    for directory, label in places:
        found, place, hint = _lookup_in(directory, filename, label)
        if found is not None:
            return found
        searched.append(place)
        if hint:
            hints.append(hint)
    message = f"{filename}: XML_Name {xml_name!r} not found; searched: " + "; ".join(searched)
    if hints:
        message += " (" + "; ".join(hints) + ")"
    raise ConfigError(message)


def _read_capped(path: Path) -> bytes:
    # The one guard for every file a user names (FIFOs, devices, size): see _files.
    return read_capped(path, max_bytes=MAX_CONFIG_BYTES, name=path.name, what=str(path))


def _too_big(fname: str) -> str:
    return f"{fname}: file is larger than {MAX_CONFIG_BYTES} bytes"


def load_config(
    name_or_path: str | os.PathLike[str],
    *,
    config_dir: str | os.PathLike[str] | None = None,
) -> EkiConfig:
    """Find (see :func:`find_config`), read and parse a configuration file.

    Args:
        name_or_path: An ``XML_Name`` such as ``"XML_Kuka_MSR"``, or a path.
        config_dir: A directory searched before the current working directory.

    Returns:
        The checked configuration; its ``source`` is the path that was read.

    Raises:
        ConfigError: The file was not found, could not be read, is larger than
            :data:`MAX_CONFIG_BYTES`, or is not a valid configuration.
        TypeError: ``name_or_path`` is not a str or a str path.
    """
    path = find_config(name_or_path, config_dir=config_dir)
    return parse_config(_read_capped(path), source=str(path))


# --------------------------------------------------------------------------- parsing


def _show(text: str) -> str:
    """Quote a value from the file for a message, cut short so messages stay short."""
    if len(text) > _SHOW_MAX:
        text = text[:_SHOW_MAX] + "..."
    return repr(text)


def _localname(name: str | bytes) -> str:
    text = name if isinstance(name, str) else name.decode("utf-8", "replace")
    return text.rsplit("}", 1)[-1]  # drop a "{namespace}" prefix if any


@attrs.define
class _Internal:
    """The <INTERNAL> settings while parsing, preset to the defaults."""

    alive_flag: int | None = None
    buffsize: int = _DEFAULT_BUFFSIZE
    connect_ms: int = _DEFAULT_CONNECT_MS
    receive_ms: int = _DEFAULT_RECEIVE_MS


class _Parser:
    """One parse of one file: keeps the file name for messages."""

    def __init__(self, fname: str) -> None:
        self.fname = fname

    def error(self, where: str, problem: str) -> ConfigError:
        return ConfigError(f"{self.fname}: {where}: {problem}")

    # -- structure

    def children(
        self,
        parent: etree._Element,
        known: frozenset[str],
        *,
        repeatable: frozenset[str] = frozenset(),
    ) -> dict[str, list[etree._Element]]:
        """Index ``parent``'s child elements by upper-cased name.

        Names in ``known`` may appear once unless also in ``repeatable``; others are
        ignored (logged at DEBUG).
        """
        found: dict[str, list[etree._Element]] = {}
        for child in parent.iterchildren():
            tag: object = child.tag
            if not isinstance(tag, str):  # comments/PIs are removed; be safe anyway
                continue
            key = _localname(tag).upper()
            if key not in known:
                _log.debug(
                    "%s: ignoring unknown element <%s> in <%s> (line %s)",
                    self.fname,
                    _localname(tag)[:_SHOW_MAX],
                    _localname(parent.tag).upper(),
                    child.sourceline,
                )
                continue
            seen = found.setdefault(key, [])
            if seen and key not in repeatable:
                raise self.error(
                    f"<{key}>",
                    f"appears more than once (lines {seen[0].sourceline} and "
                    f"{child.sourceline}); it must be unique",
                )
            seen.append(child)
        return found

    def required(
        self, found: Mapping[str, list[etree._Element]], key: str, parent: str
    ) -> etree._Element:
        if key not in found:
            raise self.error(f"<{key}>", f"missing (required in {parent})")
        return found[key][0]

    @staticmethod
    def optional(found: Mapping[str, list[etree._Element]], key: str) -> etree._Element | None:
        items = found.get(key)
        return items[0] if items else None

    def attributes(self, element: etree._Element, known: Mapping[str, str]) -> dict[str, str]:
        """Return ``element``'s attributes keyed by canonical name (``known`` values).

        ``known`` maps upper-cased names to their canonical spelling.
        """
        tag = _localname(element.tag).upper()
        result: dict[str, str] = {}
        for raw_name, raw_value in element.items():
            name = _localname(raw_name)
            value = raw_value if isinstance(raw_value, str) else raw_value.decode()
            canonical = known.get(name.upper())
            if canonical is None:
                _log.debug(
                    "%s: ignoring unknown attribute %s of <%s> (line %s)",
                    self.fname,
                    name[:_SHOW_MAX],
                    tag,
                    element.sourceline,
                )
                continue
            if canonical in result:
                # Set_Flag="1" SET_FLAG="2" is legal XML but ambiguous here.
                raise self.error(f"<{tag} {canonical}>", "given more than once")
            result[canonical] = value
        return result

    def text(self, element: etree._Element) -> str:
        tag = _localname(element.tag).upper()
        if len(element):
            raise self.error(f"<{tag}>", "must contain only text, not elements")
        return (element.text or "").strip()

    # -- values

    def integer(self, where: str, text: str, lo: int, hi: int) -> int:
        value = text.strip()
        if not _DECIMAL.fullmatch(value):
            raise self.error(where, f"{_show(text)} is not a plain decimal integer")
        if len(value.lstrip("-")) > _MAX_DIGITS or not lo <= int(value) <= hi:
            raise self.error(where, f"{_show(text)} is out of range {lo}..{hi}")
        return int(value)

    def ip(self, element: etree._Element) -> str:
        text = self.text(element)
        if not text:
            raise self.error("<IP>", "is empty; an IP address is required")
        try:
            return str(ipaddress.ip_address(text))
        except ValueError:
            raise self.error("<IP>", f"{_show(text)} is not an IP address") from None

    def eos(self, where: str, text: str) -> tuple[bytes, ...]:
        # One set of EOS rules for the whole package: framing.parse_eos's.
        try:
            return parse_eos(text)
        except ValueError as exc:
            # "EOS '13,256': ..." reads "<ELEMENT EOS>: '13,256': ..." here.
            raise self.error(where, str(exc).removeprefix("EOS ")) from None

    # -- sections

    def parse(self, root: etree._Element, source: str) -> EkiConfig:
        root_tag = _localname(root.tag)
        if root_tag.upper() != "ETHERNETKRL":
            raise self.error(
                f"<{root_tag[:_SHOW_MAX]}>", "wrong root element; expected <ETHERNETKRL>"
            )
        top = self.children(root, frozenset({"CONFIGURATION", "RECEIVE", "SEND"}))
        configuration = self.required(top, "CONFIGURATION", "<ETHERNETKRL>")
        receive = self.required(top, "RECEIVE", "<ETHERNETKRL>")
        # <SEND> describes what the robot sends; mmkuka builds its own requests.

        sections = self.children(configuration, frozenset({"EXTERNAL", "INTERNAL"}))
        external = self.required(sections, "EXTERNAL", "<CONFIGURATION>")
        internal = self.optional(sections, "INTERNAL")

        ext = self.children(external, frozenset({"IP", "PORT", "TYPE"}))
        ip = self.ip(self.required(ext, "IP", "<EXTERNAL>"))
        port_element = self.required(ext, "PORT", "<EXTERNAL>")
        port = self.integer("<PORT>", self.text(port_element), *_PORT_RANGE)
        type_element = self.optional(ext, "TYPE")
        if type_element is not None:
            peer_type = self.text(type_element)
            if peer_type.upper() != "SERVER":
                raise self.error(
                    "<TYPE>",
                    f"{_show(peer_type)} is not supported; mmkuka connects as a client, "
                    "so the external system must be the Server",
                )

        settings = _Internal()
        if internal is not None:
            self.internal(internal, settings)

        return EkiConfig(
            source=source,
            name=PurePath(source).stem or source,
            ip=ip,
            port=port,
            connect_timeout_s=settings.connect_ms / 1000,
            receive_timeout_s=settings.receive_ms / 1000,
            alive_flag=settings.alive_flag,
            buffsize_limit=settings.buffsize,
            receive=self.receive(receive),
        )

    def internal(self, internal: etree._Element, out: _Internal) -> None:
        known = frozenset({"ALIVE", "BUFFERING", "BUFFSIZE", "TIMEOUT", "MESSAGES", "PROTOCOL"})
        found = self.children(internal, known)

        alive = self.optional(found, "ALIVE")
        if alive is not None:
            attributes = self.attributes(alive, {"SET_FLAG": "Set_Flag"})
            if "Set_Flag" in attributes:
                out.alive_flag = self.integer(
                    "<ALIVE Set_Flag>", attributes["Set_Flag"], *_FLAG_RANGE
                )

        buffering = self.optional(found, "BUFFERING")
        if buffering is not None:
            attributes = self.attributes(buffering, {"MODE": "Mode", "LIMIT": "Limit"})
            if "Mode" in attributes and attributes["Mode"].strip().upper() not in _BUFFERING_MODES:
                raise self.error(
                    "<BUFFERING Mode>", f"{_show(attributes['Mode'])} is not FIFO or LIFO"
                )
            if "Limit" in attributes:
                self.integer("<BUFFERING Limit>", attributes["Limit"], *_BUFFERING_LIMIT_RANGE)

        buffsize = self.optional(found, "BUFFSIZE")
        if buffsize is not None:
            attributes = self.attributes(buffsize, {"LIMIT": "Limit"})
            if "Limit" in attributes:
                out.buffsize = self.integer(
                    "<BUFFSIZE Limit>", attributes["Limit"], *_BUFFSIZE_RANGE
                )

        timeout = self.optional(found, "TIMEOUT")
        if timeout is not None:
            attributes = self.attributes(timeout, {"CONNECT": "Connect", "RECEIVE": "Receive"})
            if "Connect" in attributes:
                out.connect_ms = self.integer(
                    "<TIMEOUT Connect>", attributes["Connect"], *_TIMEOUT_MS_RANGE
                )
            if "Receive" in attributes:
                out.receive_ms = self.integer(
                    "<TIMEOUT Receive>", attributes["Receive"], *_RECEIVE_MS_RANGE
                )

        messages = self.optional(found, "MESSAGES")
        if messages is not None:
            self.attributes(messages, {"DISPLAY": "Display", "LOGGING": "Logging"})

        protocol = self.optional(found, "PROTOCOL")
        if protocol is not None:
            name = self.text(protocol)
            if name.upper() != "TCP":
                raise self.error(
                    "<PROTOCOL>", f"{_show(name)} is not supported; mmkuka speaks TCP only"
                )

    def receive(self, receive: etree._Element) -> ReceiveElement:
        kinds = self.children(receive, frozenset({"RAW", "XML"}))
        if "XML" in kinds:
            raise self.error(
                "<RECEIVE><XML>",
                "mmkuka cannot use XML-type receive elements; use one "
                '<RAW><ELEMENT Type="STREAM" EOS="..."/></RAW>',
            )
        raw = self.required(kinds, "RAW", "<RECEIVE>")
        elements = self.children(raw, frozenset({"ELEMENT"}), repeatable=frozenset({"ELEMENT"}))
        items = elements.get("ELEMENT", [])
        if len(items) != 1:
            raise self.error(
                "<RECEIVE><RAW><ELEMENT>",
                f"found {len(items)}; mmkuka needs exactly one STREAM element",
            )
        element = items[0]
        known = {
            "TAG": "Tag",
            "TYPE": "Type",
            "SET_FLAG": "Set_Flag",
            "EOS": "EOS",
            "SIZE": "Size",
        }
        attributes = self.attributes(element, known)
        for required in ("Tag", "Type", "EOS"):
            if required not in attributes:
                raise self.error(f"<ELEMENT {required}>", "missing (required)")
        tag = attributes["Tag"].strip()
        if not tag:
            raise self.error("<ELEMENT Tag>", "is empty")
        kind = attributes["Type"].strip().upper()
        set_flag = None
        if "Set_Flag" in attributes:
            set_flag = self.integer("<ELEMENT Set_Flag>", attributes["Set_Flag"], *_FLAG_RANGE)
        if "Size" in attributes:
            self.integer("<ELEMENT Size>", attributes["Size"], *_SIZE_RANGE)
        eos = self.eos("<ELEMENT EOS>", attributes["EOS"])
        try:
            return ReceiveElement(tag=tag, type=kind, set_flag=set_flag, eos=eos)
        except ConfigError as exc:  # the Type rule lives with ReceiveElement
            raise self.error("<ELEMENT Type>", str(exc).split(": ", 1)[1]) from None


def _declaration(data: bytes) -> re.Match[bytes] | None:
    """The first ``<!DOCTYPE``/``<!ENTITY`` outside comments, CDATA and PIs, if any.

    Linear: each piece of text is skipped with one ``find`` of its end. An unterminated
    comment (or CDATA, or PI) ends the scan: the parser refuses such a file anyway, and
    after parsing the tree is checked for a DOCTYPE once more.
    """
    pos = 0
    while (match := _DTD_MARKUP.search(data, pos)) is not None:
        end = _TEXT_ENDS.get(match.group())
        if end is None:
            return match  # a declaration
        close = data.find(end, match.end())
        if close < 0:
            return None
        pos = close + len(end)
    return None


def _hardened_parser() -> etree.XMLParser:
    # A fresh explicit parser on every call: lxml's global default parser can be
    # replaced by any other library in the process (etree.set_default_parser).
    return etree.XMLParser(
        # Decode as UTF-8 whatever the file declares, so the byte scan for <!DOCTYPE
        # cannot be dodged with UTF-16 or another declared encoding.
        encoding="utf-8",
        resolve_entities=False,
        no_network=True,
        load_dtd=False,
        dtd_validation=False,
        huge_tree=False,
        remove_comments=True,
        remove_pis=True,
    )


def parse_config(data: bytes, *, source: str = "<bytes>") -> EkiConfig:
    """Parse and check the contents of an EthernetKRL XML file.

    Structure read (tag and attribute names are case-insensitive)::

        <ETHERNETKRL>
          <CONFIGURATION>
            <EXTERNAL> <IP>..</IP> <PORT>..</PORT> [<TYPE>Server</TYPE>] </EXTERNAL>
            [<INTERNAL> [<ALIVE Set_Flag/>] [<BUFFERING Mode Limit/>]
                        [<BUFFSIZE Limit/>] [<TIMEOUT Connect Receive/>]
                        [<MESSAGES Display Logging/>] [<PROTOCOL>TCP</PROTOCOL>]
            </INTERNAL>]
          </CONFIGURATION>
          <RECEIVE> <RAW> <ELEMENT Tag Type="STREAM" EOS [Set_Flag] [Size]/> </RAW>
          </RECEIVE>
          [<SEND>..</SEND>]   (ignored)
        </ETHERNETKRL>

    Defaults for what the file leaves out: BUFFERING FIFO, Limit 16; BUFFSIZE Limit
    16384; no alive or receive flag; no MESSAGES. The TIMEOUT defaults, Connect 2000 ms
    and Receive 5000 ms, are mmkuka's own choice, not KUKA's. Unknown elements and
    attributes are ignored (logged at DEBUG on ``mmkuka.config``).

    Args:
        data: The file's bytes (UTF-8 or ASCII), at most :data:`MAX_CONFIG_BYTES`;
            a bytearray or memoryview is accepted too.
        source: Where the bytes came from; used in messages and kept in the result.

    Returns:
        The checked configuration.

    Raises:
        ConfigError: The data is too large, not UTF-8, contains a DOCTYPE or ENTITY
            declaration, is not well-formed XML, lacks a required element, repeats a
            unique one, or holds a value out of range. The message names the file,
            the element and the problem.
        TypeError: ``data`` is not bytes-like.
    """
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise TypeError(f"data must be bytes, got {type(data).__name__}")
    data = bytes(data)
    fname = PurePath(source).name or source
    if len(data) > MAX_CONFIG_BYTES:
        raise ConfigError(_too_big(fname))
    try:
        data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{fname}: not valid UTF-8 at byte {exc.start} "
            "(EthernetKRL files must be UTF-8 or ASCII)"
        ) from None
    nul = data.find(b"\0")
    if nul >= 0:
        raise ConfigError(
            f"{fname}: contains a NUL byte at byte {nul} "
            "(UTF-16/UTF-32 files are not supported; save it as UTF-8)"
        )
    match = _declaration(data)
    if match is not None:
        line = data.count(b"\n", 0, match.start()) + 1
        keyword = match.group()[2:].decode("ascii").upper()  # without the "<!"
        raise ConfigError(
            f"{fname}: <!{keyword}> (line {line}): document type and entity declarations "
            "are not allowed"
        )
    try:
        root = etree.fromstring(data, _hardened_parser())
    except etree.LxmlError as exc:
        # exc.msg lacks lxml's "(<string>, line 1)" suffix, which names no real file.
        detail = getattr(exc, "msg", None) or str(exc)
        raise ConfigError(f"{fname}: malformed XML: {detail}") from exc
    # Any: lxml-stubs lack DocInfo.doctype, which lxml has had for many releases.
    docinfo: Any = root.getroottree().docinfo
    if docinfo.doctype:
        raise ConfigError(f"{fname}: <!DOCTYPE>: document type declarations are not allowed")
    return _Parser(fname).parse(root, source)
