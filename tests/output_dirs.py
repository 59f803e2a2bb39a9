"""Output folders that cannot take results, shared by the tests of the runner and the CLI."""

import os


def unwritable_outs(tmp_path):
    """Paths no result can be written to: a file, a folder below a file and, unless the
    tests run as root (which writes into read-only folders anyway), a read-only folder and
    a folder below it."""
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    outs = [blocker, blocker / "sub"]
    if os.geteuid() != 0:
        locked = tmp_path / "locked"
        locked.mkdir(mode=0o500)
        outs += [locked, locked / "sub"]
    return outs
