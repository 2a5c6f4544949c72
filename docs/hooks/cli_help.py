"""MkDocs hook: ``<!-- usignal3d-help COMMAND -->`` in a page becomes that command's --help.

The command-line guide then always shows the options of the code it was built from.
"""

from __future__ import annotations

import argparse
import re

_MARKER = re.compile(r"^<!-- usignal3d-help (\w[\w-]*) -->$", re.MULTILINE)


def _help_text(command: str) -> str:
    from napari_usignal3d.cli import build_parser

    parser = build_parser()
    sub = next(
        a for a in parser._actions if isinstance(a, argparse._SubParsersAction)
    )
    if command not in sub.choices:
        raise ValueError(
            f"cli.md names `usignal3d {command}`, which does not exist"
        )
    return sub.choices[command].format_help()


def on_page_markdown(markdown: str, page, config, files) -> str:
    def block(match: re.Match) -> str:
        command = match.group(1)
        body = "\n".join(
            "        " + line for line in _help_text(command).splitlines()
        )
        return f'??? note "All options of `usignal3d {command}`"\n\n    ```text\n{body}\n    ```'

    return _MARKER.sub(block, markdown)
