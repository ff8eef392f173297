"""The repository stands on its own: every repository path its code, tests, docs and configs
write down exists, and nothing points outside it.

Scanned: every ``.py``, ``.md``, ``.yaml`` and ``.yml`` file git knows (tracked, or untracked and
not ignored: what the next commit holds), except the generated report folders under
``docs/results/*/`` (written by ``lle-service report``, not by hand; the write-up beside each
page, its ``README.md``, is written by hand and scanned) and the vendored KubeRay CRDs under
``deploy/kuberay/crds/``. Checked in each:

* **Repository paths**: a token that starts with one of the repository's top-level folders
  (``lle_service/``, ``tests/``, ``docs/`` ...: :data:`TOP_FOLDERS`) or is a top-level file name
  (:data:`TOP_FILES`) must exist, relative to the repository root. Trailing punctuation, a
  ``:line`` or ``::test`` suffix and a ``§N`` section number are not part of the path.
* **Markdown links**: a relative link target in a ``.md`` file, resolved against that file's
  folder (its ``#anchor`` dropped), must exist.
* **Section numbers**: a ``docs/design.md §N`` is one of its numbered sections, and a ``§CN``
  (the catch task specification's subsections) is one of ``docs/environments.md``'s headings.
* **Nothing outside**: no reference to the ``shared/`` specs, probes or paper that sit beside
  the checkout (a reader of the repository does not have them).
* **No tracker citations**: no "issue N" citations; the reason itself belongs in the text.
  Upstream bug references written ``project#N`` (e.g. ``pytest-xdist#1386``) stay.

Each failure lists every offender as ``file:line: reference``.
"""

from __future__ import annotations

import re
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SUFFIXES = (".py", ".md", ".yaml", ".yml")
#: Tracked files that are not scanned, and why.
EXCLUDED = (
    # Output of `lle-service report` (figures, tables, the page): generated, not written by hand;
    # the result's write-up beside it (README.md) is.
    re.compile(r"^docs/results/[^/]+/(?!README\.md$)"),
    # KubeRay's own CRDs, vendored unchanged.
    re.compile(r"^deploy/kuberay/crds/"),
)
TOP_FOLDERS = ("lle_service", "rllib_models", "tests", "docs", "benchmarks", "tune_configs",
               "deploy", "examples", ".ci")  # fmt: skip
TOP_FILES = ("README.md", "pyproject.toml", "Makefile", "requirements.lock")

# A path is letters, digits, _ - . / and the placeholder characters * ? { } < >; it starts
# where no path character precedes it (so `/mnt/shared/docs/x` or `a/tests/b` do not start a
# repository path at their inner folder) and ends before anything else (":12", "::test", "§4",
# a space, a quote, a backtick, a bracket of a usage line like "[--file PATH]").
_PATH_CHARS = r"[\w./*?{}<>-]"
_REPO_PATH = re.compile(
    r"(?<![\w./-])(?:" + "|".join(re.escape(f) for f in TOP_FOLDERS) + r")/" + _PATH_CHARS + "*"
    r"|(?<![\w./-])(?:" + "|".join(re.escape(f) for f in TOP_FILES) + r")(?![\w-])"
)
_MARKDOWN_LINK = re.compile(r"!?\[[^\]\n]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")
_OUTSIDE = re.compile(r"(?<![\w-])(?:\.\./)*shared/(?:specs|probes|paper)\b[\w./-]*")
# The word issue or issues, then a number: with a space, a "#", a "-" or a line break between
# (the detector test below spells the cases out).
_ISSUE = re.compile(r"\b[Ii]ssues?[\s-]*#?\d+")
# `design.md §4` and `§C3.2`; a letter after the § (`docs/design.md §N`) is a placeholder and
# does not match, and a full stop after the number is the sentence's.
_DESIGN_SECTION = re.compile(r"design\.md,? §(\d+)")
_CATCH_SECTION = re.compile(r"§(C\d+(?:\.\d+)?)")
# A template or glob stands for many paths, not one: `docs/results/<name>/`, `tests/test_*.py`,
# `{prefix}base:...`; an all-capitals segment is a placeholder too (`docs/results/NAME/`).
_PLACEHOLDER = re.compile(r"[*?{}<>]|(?:^|/)[A-Z][A-Z_]+(?:/|$)")


def _git(*args: str, stdin: str | None = None) -> str:
    return subprocess.run(["git", "-C", str(REPO), *args], input=stdin, capture_output=True,
                          text=True, check=True).stdout  # fmt: skip


@pytest.fixture(scope="module")
def scanned() -> list[tuple[str, str]]:
    """(repository-relative path, text) of every scanned file."""
    try:
        listed = _git("ls-files", "--cached", "--others", "--exclude-standard", "-z")
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: the scanned set is what git lists")
    files = []
    for rel in sorted(set(listed.split("\0")) - {""}):
        if not rel.endswith(SUFFIXES) or any(p.search(rel) for p in EXCLUDED):
            continue
        path = REPO / rel
        if path.is_file():  # a tracked file deleted in the work tree is not there to read
            files.append((rel, path.read_text(encoding="utf-8")))
    assert len(files) > 50, "the scan found almost nothing: wrong root?"
    return files


def _line(text: str, offset: int) -> int:
    return text.count("\n", 0, offset) + 1


def _clean(token: str) -> str:
    """The path a token names: without trailing punctuation or a trailing ``...``."""
    return token.rstrip(".,;:!)'\"`")


def repo_path_references(text: str) -> Iterator[tuple[int, str]]:
    """(offset, path) of every repository path written in ``text``."""
    for match in _REPO_PATH.finditer(text):
        token = _clean(match.group(0))
        if token:
            yield match.start(), token


def markdown_link_targets(text: str) -> Iterator[tuple[int, str]]:
    """(offset, target without its #anchor) of every relative link in markdown ``text``."""
    for match in _MARKDOWN_LINK.finditer(text):
        target = match.group(1)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue  # a URL (https:, mailto:) or an anchor in the same page
        yield match.start(1), target.split("#", 1)[0]


def _ignored(paths: set[str]) -> set[str]:
    """The paths git ignores: outputs the code writes at run time (``reports/``,
    ``ray_results/``, ``lle_service/_provenance.json`` ...), which a checkout does not hold."""
    if not paths:
        return set()
    try:
        out = _git("check-ignore", "--no-index", "--stdin", stdin="\n".join(sorted(paths)))
    except subprocess.CalledProcessError as err:
        if err.returncode == 1:  # none of them is ignored
            return set()
        raise
    return set(out.splitlines())


def _missing(found: list[tuple[str, int, str, Path]]) -> list[str]:
    """Offenders among (file, line, written reference, resolved path): those that do not
    exist, are not a placeholder and are not a git-ignored run-time output."""
    inside: dict[tuple[str, int, str], str | None] = {}  # None: it resolves outside
    for file, line, ref, path in found:
        if _PLACEHOLDER.search(ref) or path.exists():
            continue
        resolved = path.resolve()
        inside[file, line, ref] = (
            resolved.relative_to(REPO).as_posix() if resolved.is_relative_to(REPO) else None
        )
    ignored = _ignored({r for r in inside.values() if r})
    return sorted({f"{f}:{n}: {ref}" for (f, n, ref), r in inside.items()
                   if r is None or r not in ignored})  # fmt: skip


# ---------------------------------------------------------------- the repository


def test_every_repository_path_that_is_written_down_exists(scanned):
    found = []
    for rel, text in scanned:
        for offset, token in repo_path_references(text):
            found.append((rel, _line(text, offset), token, REPO / token))
    assert len(found) > 200, "almost no paths found: the pattern is broken"
    offenders = _missing(found)
    assert not offenders, "paths that do not exist:\n" + "\n".join(offenders)


def test_every_relative_markdown_link_resolves(scanned):
    found = []
    for rel, text in scanned:
        if rel.endswith(".md"):
            for offset, target in markdown_link_targets(text):
                if target:
                    found.append((rel, _line(text, offset), target,
                                  (REPO / rel).parent / target))  # fmt: skip
    assert len(found) > 10, "almost no links found: the pattern is broken"
    offenders = _missing(found)
    assert not offenders, "links that do not resolve:\n" + "\n".join(offenders)


def _headings(doc: str, pattern: str) -> set[str]:
    text = (REPO / doc).read_text(encoding="utf-8")
    return set(re.findall(pattern, text, flags=re.MULTILINE))


def test_every_cited_section_exists(scanned):
    design = _headings("docs/design.md", r"^## (\d+)\. ")
    catch = _headings("docs/environments.md", r"^#{3,4} (C\d+(?:\.\d+)?)\.? ")
    assert len(design) >= 9 and len(catch) >= 11, (design, catch)
    offenders = []
    for rel, text in scanned:
        for m in _DESIGN_SECTION.finditer(text):
            if m.group(1) not in design:
                offenders.append(f"{rel}:{_line(text, m.start())}: design.md §{m.group(1)}")
        for m in _CATCH_SECTION.finditer(text):
            if m.group(1) not in catch:
                offenders.append(f"{rel}:{_line(text, m.start())}: §{m.group(1)}")
    assert not offenders, "sections that do not exist:\n" + "\n".join(offenders)


def test_nothing_points_outside_the_repository(scanned):
    offenders = [f"{rel}:{_line(text, m.start())}: {m.group(0)}"
                 for rel, text in scanned for m in _OUTSIDE.finditer(text)]  # fmt: skip
    assert not offenders, "references to files outside the repository:\n" + "\n".join(offenders)


def test_no_issue_tracker_citations(scanned):
    offenders = [f"{rel}:{_line(text, m.start())}: {' '.join(m.group(0).split())}"
                 for rel, text in scanned for m in _ISSUE.finditer(text)]  # fmt: skip
    assert not offenders, (
        "issue-number citations (say the reason itself instead):\n" + "\n".join(offenders)
    )


# ---------------------------------------------------------------- the detectors themselves
# The samples are assembled from pieces so that this file's own text holds none of them.


def test_path_tokens_are_cut_where_the_path_ends():
    text = ("see `docs/design.md` §4, tests/test_sweep.py::test_x and lle_service/cli.py:12; "
            "also benchmarks/. and README.md.")  # fmt: skip
    assert [t for _, t in repo_path_references(text)] == [
        "docs/design.md", "tests/test_sweep.py", "lle_service/cli.py", "benchmarks/", "README.md",
    ]  # fmt: skip
    # Not a repository path: a folder of the same name inside another path, a dotted module.
    assert list(repo_path_references("/mnt/x/docs/a.md deploy.kuberay lle_service.cli")) == []


def test_a_missing_path_is_reported_with_file_and_line_and_placeholders_are_not():
    missing = "docs/" + "no_such_file.md"
    found = [("a.md", 3, missing, REPO / missing),
             ("a.md", 4, "docs/results/<name>/", REPO / "docs/results/<name>/"),
             ("a.md", 5, "tests/test_*.py", REPO / "tests/test_*.py"),
             ("a.md", 6, "docs/results/NAME/report.html", REPO / "docs/results/NAME/report.html"),
             ("a.md", 7, "docs/design.md", REPO / "docs/design.md")]  # fmt: skip
    assert _missing(found) == [f"a.md:3: {missing}"]


def test_git_ignored_run_time_outputs_are_allowed_and_outside_paths_are_not():
    found = [("b.py", 1, "reports/x.html", REPO / "reports" / "x.html"),
             ("b.py", 2, "../elsewhere.md", REPO.parent / "elsewhere.md")]  # fmt: skip
    assert _missing(found) == ["b.py:2: ../elsewhere.md"]


def test_markdown_links_skip_urls_and_anchors():
    text = "[a](design.md#2-layers) [b](https://example.org/x.md) [c](#costs) ![d](img/x.png)"
    assert [t for _, t in markdown_link_targets(text)] == ["design.md", "img/x.png"]


def test_outside_and_issue_patterns_catch_what_they_must():
    spec = "sha" + "red/" + "specs/x.md"
    assert _OUTSIDE.search(f"see {spec}") and _OUTSIDE.search(f"../{spec}")
    assert not _OUTSIDE.search("/mnt/sha" + "red/ray_results")
    for citation in ("iss" + "ue 12", "(Iss" + "ue 13 part 2)", "iss" + "ues 12-15",
                     "iss" + "ue #7", "iss" + "ue\n12"):  # fmt: skip
        assert _ISSUE.search(citation), citation
    assert not _ISSUE.search("pytest-xdist#" + "1386 is upstream; the issue is open")
