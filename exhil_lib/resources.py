"""Finding the project's data files by name: one resolver for every kind.

A profile, a machine, a scenario, a gain set (and any later kind: a campaign, an EDS) is either a path
to a file or a name looked up in its package's data folder (installed with the package):

    path = find_resource("scenario", "s1", "exhil_lib.scenarios")     # .../scenarios/s1.toml
    path = find_resource("EDS", "cia408_valve", "dbc", suffix=".eds", folder="eds")   # .../dbc/eds/cia408_valve.eds

A name that is neither raises `NotFound` with the names that do exist.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

from exhil_lib.errors import BadValue, NotFound


def data_dir(package: str, folder: str = "") -> Path:
    """The folder of a data package (e.g. exhil_lib.profiles -> profiles/), or a data folder inside a
    package (e.g. dbc, "eds" -> dbc/eds/, the contract's EDS files)."""
    root = Path(str(resources.files(package)))
    return root / folder if folder else root


def known_names(package: str, suffix: str = ".toml", folder: str = "") -> list[str]:
    """The names a data package (or its data folder) offers: its files with `suffix`, in subfolders as sub/name."""
    root = data_dir(package, folder)
    return sorted(str(p.relative_to(root).with_suffix("")) for p in root.rglob(f"*{suffix}"))


def find_resource(kind: str, name_or_path: str | Path, package: str, *, suffix: str = ".toml",
                  aliases=None, folder: str = "") -> Path:
    """A file given as a path (with `suffix`), or by name in `package`'s folder (or its data `folder`).

    aliases: a function giving other spellings of a name to try (e.g. mini-excavator -> mini_excavator)."""
    p = Path(name_or_path)
    if p.suffix == suffix and p.is_file():
        return p
    root = data_dir(package, folder)
    names = [str(name_or_path)] + (list(aliases(str(name_or_path))) if aliases else [])
    for name in names:
        candidate = root / f"{name}{suffix}"
        if candidate.is_file():
            return candidate
    if p.suffix == suffix:
        raise NotFound(f"no {kind} file {str(name_or_path)!r}")
    known = known_names(package, suffix, folder)
    raise NotFound(f"no {kind} {str(name_or_path)!r}: not a {suffix} file, and not one of "
                   f"{', '.join(known) if known else '(none)'}")


def read_toml(path: str | Path) -> dict:
    """A TOML file as a dict (a fresh one: the caller may change it); a malformed one is the user's to fix,
    named with its path and line. Parsed once per process while the file stays as it was (its size and
    modification time): a campaign's samples and a tuner's runs read the same machine and profile files
    thousands of times (3 ms a sample)."""
    import copy
    import tomllib
    path = Path(path)
    try:
        st = path.stat()
        key = (str(path.resolve()), st.st_mtime_ns, st.st_size)
        parsed = _PARSED.get(key)
        if parsed is None:
            parsed = tomllib.loads(path.read_text())
            if len(_PARSED) > 256:
                _PARSED.clear()
            _PARSED[key] = parsed
        return copy.deepcopy(parsed)
    except tomllib.TOMLDecodeError as exc:
        raise BadValue(f"{path}: malformed TOML: {exc}") from None
    except FileNotFoundError:
        raise NotFound(f"no file {str(path)!r}") from None
    except UnicodeDecodeError:
        raise BadValue(f"{path}: not a TOML file (not text)") from None
    except OSError as exc:                       # a directory, a file this user may not read
        raise BadValue(f"{path}: cannot read it: {exc.strerror or exc}") from None


_PARSED: dict = {}
