"""Debian's archive, read with the standard library: a package's stanza in a suite's Packages index, its
download (SHA256 checked), and the files of a .deb (an ar archive around data.tar.*).
"""

from __future__ import annotations

import hashlib
import io
import lzma
import os
import shutil
import subprocess
import tarfile
import urllib.request
from pathlib import Path

from exhil_dev.uml.host import UmlError, say

MIRROR = os.environ.get("EXHIL_UML_MIRROR", "http://deb.debian.org/debian").rstrip("/")


def _http(url: str, timeout: float = 60):
    req = urllib.request.Request(url, headers={"User-Agent": "excavator-hil uml setup"})
    return urllib.request.urlopen(req, timeout=timeout)


_INDEX_CACHE: dict[tuple[str, str], dict[str, str] | None] = {}


def find_package(suite: str, package: str) -> dict[str, str] | None:
    """The stanza of ``package`` in ``suite``'s main/binary-amd64 Packages index."""
    key = (suite, package)
    if key in _INDEX_CACHE:
        return _INDEX_CACHE[key]
    url = f"{MIRROR}/dists/{suite}/main/binary-amd64/Packages.xz"
    found: dict[str, str] | None = None
    try:
        resp = _http(url)
    except OSError as e:
        raise UmlError(f"cannot download {url}: {getattr(e, 'reason', e)}") from None
    with resp, lzma.open(resp, "rt", encoding="utf-8", errors="replace") as f:
        stanza: dict[str, str] = {}
        want = f"Package: {package}\n"
        inside = False
        for line in f:
            if line == "\n":
                if inside:
                    found = stanza
                    break
                continue
            if line.startswith("Package: "):
                inside = line == want
                stanza = {}
            if inside and not line.startswith(" ") and ":" in line:
                k, _, v = line.partition(":")
                stanza[k] = v.strip()
        else:
            if inside:
                found = stanza
    _INDEX_CACHE[key] = found
    return found


def download(stanza: dict[str, str], dest: Path) -> Path:
    url = f"{MIRROR}/{stanza['Filename']}"
    out = dest / os.path.basename(stanza["Filename"])
    size = int(stanza.get("Size", "0"))
    say(f"downloading {os.path.basename(url)} ({size / 1e6:.0f} MB)")
    h = hashlib.sha256()
    with _http(url, timeout=120) as resp, open(out, "wb") as f:
        while chunk := resp.read(1 << 20):
            h.update(chunk)
            f.write(chunk)
    if stanza.get("SHA256") and h.hexdigest() != stanza["SHA256"]:
        raise UmlError(f"{url}: SHA256 mismatch (got {h.hexdigest()})")
    return out


def _deb_data(deb: Path) -> tarfile.TarFile:
    """The data.tar.* member of a .deb (an ar archive), opened for reading."""
    name, data = "", b""
    with open(deb, "rb") as f:
        if f.read(8) != b"!<arch>\n":
            raise UmlError(f"{deb} is not a .deb")
        while hdr := f.read(60):
            name = hdr[:16].decode().strip().rstrip("/")
            size = int(hdr[48:58].decode().strip())
            if name.startswith("data.tar"):
                data = f.read(size)
                break
            f.seek(size + (size & 1), os.SEEK_CUR)
        else:
            raise UmlError(f"{deb} has no data.tar")
    if name.endswith(".zst"):  # Python's tarfile reads xz, gz, bz2; zstd needs the tool
        zstd = shutil.which("zstd")
        if not zstd:
            raise UmlError(f"{deb}: data is zstd-compressed; install zstd")
        data = subprocess.run([zstd, "-dc"], input=data, capture_output=True, check=True).stdout
        return tarfile.open(fileobj=io.BytesIO(data), mode="r:")
    return tarfile.open(fileobj=io.BytesIO(data), mode="r:*")


def extract(deb: Path, dest: Path, keep=lambda name: True) -> list[str]:
    names = []
    with _deb_data(deb) as tar:
        members = []
        for m in tar:
            name = m.name.lstrip("./") if m.name not in (".", "./") else ""
            if not name or ".." in Path(name).parts or not keep(name):
                continue
            if (m.issym() or m.islnk()) and (m.linkname.startswith("/") or ".." in m.linkname):
                continue  # absolute links (/lib64/ld-linux...) are not needed
            if not (m.isfile() or m.isdir() or m.issym()):
                continue
            m.name = name
            members.append(m)
            names.append(name)
        kwargs = {"filter": "fully_trusted"} if hasattr(tarfile, "data_filter") else {}
        tar.extractall(dest, members=members, **kwargs)
    return names
