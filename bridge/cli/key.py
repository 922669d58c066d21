"""``mrhil key new FILE``: create the SecOC key file (128-bit AES key, mode 0600, atomic write).

The same file, named by ``[security] key_file`` or ``--key FILE`` on ``mrhil control``, ``mrhil plant``
and ``mrhil hil``, turns authenticated frames on for both sides (docs/security.md). An existing file
is never replaced without ``--force``. ``mrhil key check FILE`` loads a key file as the nodes will
(refused if the group or others can read it).
"""

from __future__ import annotations

import argparse

from bridge.cli import HelpFormatter, UsageError

HELP = "create (key new FILE) or check (key check FILE) the SecOC key file of authenticated frames"


def add_subparser(subparsers: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = subparsers.add_parser(
        "key", help=HELP, formatter_class=HelpFormatter,
        description=HELP + ". The key is 16 random bytes (os.urandom) written as hex, mode 0600, through a "
        "temporary file that is linked into place, so a crash never leaves a partial key. Keep it out of "
        "version control; give the same file to the controller and the plant (--key FILE).",
    )
    sub = p.add_subparsers(dest="key_command", metavar="ACTION", required=True)
    new = sub.add_parser("new", help="write a fresh random key to FILE (mode 0600)",
                         formatter_class=HelpFormatter)
    new.add_argument("file", metavar="FILE", help="the key file to create")
    new.add_argument("--force", action="store_true", help="replace FILE if it exists (the old key is lost)")
    new.set_defaults(func=run)
    check = sub.add_parser("check", help="load FILE as the nodes will and report",
                           formatter_class=HelpFormatter)
    check.add_argument("file", metavar="FILE", help="the key file to check")
    check.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    """Create or check the key file. A refused file (exists, mode too open, malformed) exits 2."""
    from bridge.secoc.keyfile import KeyFileError, load_key, new_key_file

    try:
        if args.key_command == "new":
            path = new_key_file(args.file, force=args.force)
            print(f"wrote a new 128-bit key to {str(path)!r} (mode 0600); give it to both sides with --key")
        else:
            load_key(args.file)
            print(f"{args.file!r}: a valid 128-bit key, mode 0600")
    except KeyFileError as err:
        raise UsageError(str(err)) from err
    return 0


KEY_HELP = ("SecOC key file (mrhil key new FILE): authenticated SENSOR and DAMPER_CMD frames, "
            "docs/security.md (default: off)")


def check_key_option(path: str | None, flag: str = "--key") -> None:
    """For the commands taking ``--key``: load the key file once, before anything is opened or sent.

    Raises :class:`bridge.cli.UsageError` (exit 2) naming the file and the problem (missing, open to
    the group or others, malformed). ``None``: authentication off, nothing to check.
    """
    if path is None:
        return
    from bridge.secoc.keyfile import KeyFileError, load_key

    try:
        load_key(path)
    except KeyFileError as err:
        raise UsageError(f"{flag}: {err}") from err
