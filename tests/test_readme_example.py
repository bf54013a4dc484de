"""The README's ``Lab`` example, verbatim, against a real lab server on loopback.

Only the URL and the token placeholder are replaced (the server runs on a free port
with the fake trial backend of test_server_fakes, so the example takes seconds).
"""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

from test_server_fakes import LabServer, lab

__all__ = ["lab"]

README = Path(__file__).resolve().parent.parent / "README.md"


def readme_lab_example() -> str:
    """The first python code block under "From a lab script"."""
    text = README.read_text(encoding="utf-8")
    section = text[text.index("### From a lab script"):]
    m = re.search(r"```python\n(.*?)```", section, re.S)
    assert m, "README: no python block under 'From a lab script'"
    return m.group(1)


def test_readme_lab_example_runs(lab: LabServer) -> None:
    code = readme_lab_example()
    assert 'Lab("http://127.0.0.1:8000", token="ebt_...")' in code
    code = code.replace("http://127.0.0.1:8000", lab.url).replace("ebt_...", str(lab.admin_token))
    out = io.StringIO()
    ns: dict = {}
    with contextlib.redirect_stdout(out):
        exec(compile(code, "README.md", "exec"), ns)  # our own README, verbatim
    printed = out.getvalue()
    assert "100%" in printed  # the progress callback ran to the end
    run, other = ns["run"], ns["other"]
    assert ns["samples"]["t"].size > 0
    assert f"{run['id']}" in printed and f"{other['id']}" in printed
