"""MAVLink 2 message signing shared by the companion and the simulator (neither imports the other).

- :mod:`mavsign.keys`: 32-byte secret keys in files (hex or binary, owner-only permissions), one per
  vehicle; :func:`read_key` validates, :func:`write_key` creates.
- :mod:`mavsign.verify`: :class:`Verifier` checks an incoming frame's signature *before* it touches
  the replay state (per (sysid, compid, link_id) timestamps, strictly increasing, within an allowed skew
  of the local clock), so that a forged frame with a far-future timestamp changes nothing.
- :mod:`mavsign.sign`: turn on signing of outgoing frames on a pymavlink ``MAVLink`` encoder and keep its
  timestamp tied to the wall clock; build and read SETUP_SIGNING (message 256).
- :mod:`mavsign.provision`: give an autopilot its key with SETUP_SIGNING over a trusted link and check
  that it answers signed.

Command line: ``python -m mavsign create PATH [--format hex|binary]`` and
``python -m mavsign create-dir DIR --sysids 1 2 3``, ``python -m mavsign check PATH``,
``python -m mavsign provision --url CONNECTION --sysid N PATH`` (see ``python -m mavsign -h``).
The file format and the rules are in docs/MAVLINK_SECURITY.md.
"""
from mavsign.keys import KEY_LEN, KeyFileError, key_path_for, read_key, write_key
from mavsign.sign import enable_signing, parse_setup_signing, setup_signing_fields, stamp
from mavsign.verify import MAVLINK_EPOCH_UNIX_S, Verdict, Verifier, timestamp_from_unix

__all__ = ["KEY_LEN", "KeyFileError", "key_path_for", "read_key", "write_key", "enable_signing", "stamp",
           "setup_signing_fields", "parse_setup_signing", "MAVLINK_EPOCH_UNIX_S", "Verdict", "Verifier",
           "timestamp_from_unix"]
