"""Secret signing keys in files: 32 bytes, hex (64 hex digits, optional newline) or raw binary.

The file must be a regular file readable by its owner only (mode 0600 or 0400): a key readable by
others is refused, like ssh refuses such private keys. One key per vehicle; by convention the file of
the vehicle with MAVLink system id N is ``N.key`` in a key directory (:func:`key_path_for`).
"""
from __future__ import annotations

import os
import secrets
import stat
from pathlib import Path

KEY_LEN = 32


class KeyFileError(ValueError):
    """A key file that cannot be used: ``problem`` says why, ``fix`` what to do."""

    def __init__(self, path: Path, problem: str, fix: str):
        super().__init__(f"{path}: {problem}; fix: {fix}")
        self.path, self.problem, self.fix = Path(path), problem, fix


def key_path_for(directory: str | Path, sysid: int) -> Path:
    """The key file of the vehicle with MAVLink system id ``sysid`` in ``directory``: ``<sysid>.key``."""
    return Path(directory) / f"{int(sysid)}.key"


def read_key(path: str | Path, check_permissions: bool = True) -> bytes:
    """Read and validate a key file; returns the 32 key bytes. Raises :class:`KeyFileError`."""
    p = Path(path)
    create = f"create one with: python -m mavsign create {p}"
    try:
        st = p.stat()
    except FileNotFoundError:
        raise KeyFileError(p, "the signing key file does not exist", create) from None
    except OSError as exc:
        raise KeyFileError(p, f"cannot stat the signing key file ({exc})", "check the path") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(p, "is not a regular file", "give the path of a key file")
    if check_permissions and st.st_mode & 0o077:
        raise KeyFileError(p, f"is readable or writable by group/others (mode {stat.S_IMODE(st.st_mode):04o})",
                           f"chmod 600 {p}")
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise KeyFileError(p, f"cannot read ({exc})", "check the owner and permissions") from None
    if len(raw) == KEY_LEN:
        return raw
    text = raw.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            pass
    raise KeyFileError(p, f"holds {len(raw)} bytes, not a {KEY_LEN}-byte key ({KEY_LEN} raw bytes or "
                          f"{2 * KEY_LEN} hex digits)", create + " --force")


def write_key(path: str | Path, key: bytes | None = None, fmt: str = "hex", overwrite: bool = False) -> bytes:
    """Create a key file (mode 0600) holding ``key`` (default: 32 random bytes); returns the key.

    ``fmt`` is ``"hex"`` (64 hex digits and a newline) or ``"binary"`` (32 raw bytes). Refuses to
    overwrite an existing file unless ``overwrite``.
    """
    if fmt not in ("hex", "binary"):
        raise ValueError("fmt must be 'hex' or 'binary'")
    key = secrets.token_bytes(KEY_LEN) if key is None else bytes(key)
    if len(key) != KEY_LEN:
        raise ValueError(f"a key has {KEY_LEN} bytes, got {len(key)}")
    p = Path(path)
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    fd = os.open(p, flags, 0o600)
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, (key.hex() + "\n").encode() if fmt == "hex" else key)
    finally:
        os.close(fd)
    return key
