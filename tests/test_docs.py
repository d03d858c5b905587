"""The documentation (README.md and docs/*.md): every relative link and every repository path it names exists,
every `scc-net <command> [<subcommand>] --flag` it shows is a command and a flag of that command's parser,
docs/cli.md lists every flag of every command, and README.md is short and starts with the two set-up commands.

The flags come from the parser itself (`scc_net.cli.main._parser`), so a flag removed from the code fails here
until the docs stop naming it.
"""
from __future__ import annotations

import argparse
import functools
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CLI_DOC = ROOT / "docs" / "cli.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]
SETUP = (
    "    python3 -m venv .venv && .venv/bin/pip install -e . && .venv/bin/scc-net run --policy ppo-l3 --budget 4",
    "    python3 -m venv .venv && .venv/bin/pip install -e '.[test]' && .venv/bin/python -m pytest",
)
README_MAX_LINES = 300


# ---------------------------------------------------------------- reading markdown


def split_markdown(text: str) -> tuple[list[str], list[str], str]:
    """(code lines, inline code spans, prose): code lines are those of fenced and indented code blocks, with
    trailing-backslash continuations joined; prose is the text without code blocks, code spans blanked."""
    code, prose = [], []
    fence = None
    prev_blank, in_indented = True, False
    for line in text.split("\n"):
        stripped = line.strip()
        if fence is not None:
            if stripped.startswith(fence):
                fence = None
            else:
                code.append(line)
            prose.append("")
            continue
        m = re.match(r"\s*(```+|~~~+)", line)
        if m:
            fence = m.group(1)
            prose.append("")
            prev_blank, in_indented = False, False
            continue
        indented = line.startswith("    ") and stripped != ""
        if indented and (prev_blank or in_indented):
            code.append(line)
            prose.append("")
            in_indented = True
        else:
            prose.append(line)
            if stripped:
                in_indented = False
        prev_blank = stripped == ""
    joined = "\n".join(code).replace("\\\n", " ")
    text_prose = "\n".join(prose)
    spans = [m.group(1) for m in re.finditer(r"`([^`]+)`", text_prose)]
    text_prose = re.sub(r"`[^`]+`", "", text_prose)
    return joined.split("\n"), spans, text_prose


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(text: str) -> set[str]:
    _, _, prose = split_markdown(text)
    seen: dict[str, int] = {}
    out = set()
    for m in re.finditer(r"^#{1,6}\s+(.*?)\s*#*\s*$", prose, re.M):
        s = slug(m.group(1))
        n = seen.get(s, 0)
        seen[s] = n + 1
        out.add(s if n == 0 else f"{s}-{n}")
    return out


def link_problems(page: Path, text: str | None = None) -> list[str]:
    """Relative links (and images) of a page whose file, or heading anchor, does not exist."""
    text = page.read_text() if text is None else text
    _, _, prose = split_markdown(text)
    out = []
    for m in re.finditer(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)", prose):
        target = m.group(1)
        if re.match(r"[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, frag = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            out.append(f"{page.name}: link to {target}: no such file")
        elif frag and dest.suffix == ".md" and frag not in anchors(dest.read_text() if path else text):
            out.append(f"{page.name}: link to {target}: {dest.name} has no heading #{frag}")
    return out


# ---------------------------------------------------------------- commands and flags


@functools.cache
def parser() -> argparse.ArgumentParser:
    from scc_net.cli.main import _parser

    return _parser()


def subcommands(p: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def flags(p: argparse.ArgumentParser) -> set[str]:
    return {s for a in p._actions for s in a.option_strings if s.startswith("--")}


def all_parsers() -> dict[str, argparse.ArgumentParser]:
    """'scc-net sim', 'scc-net train codec', ... -> its parser (the top level too)."""
    out = {}

    def walk(p, name):
        out[name] = p
        for n, sp in subcommands(p).items():
            walk(sp, f"{name} {n}")

    walk(parser(), "scc-net")
    return out


COMMANDS = r"(?:sim|run|replay|info|scenario|train|reproduce|plot|view|bound)"
INVOCATION = re.compile(r"(?:^|(?<=[\s/(=]))(?:scc-net|python3? -m scc_net)\s+(\S.*)")
# a code span that begins with a command name and shows a flag: `view --web`, `train codec --init kae`
BARE = re.compile(rf"^\s*({COMMANDS}\s.*?--[a-z].*)$", re.S)
SEPARATORS = re.compile(r"\s(?:\|\s|&&|;|>)|;")


def invocations(text: str) -> list[str]:
    """The text after each `scc-net` (or `python -m scc_net`) shown in a code block or code span, up to the end
    of its command (a comment, `|`, `&&`, `;`, `>`): 'sim --scenario paper-single --rate 3'. Code spans that
    begin with a command name and show a flag count as well."""
    code, spans, _ = split_markdown(text)
    out = []
    chunks = [(re.split(r"(?:^|\s)#(?:\s|$)", line)[0], False) for line in code]
    for chunk, is_span in chunks + [(s.replace("\n", " "), True) for s in spans]:
        found = False
        rest = chunk
        while True:
            m = INVOCATION.search(rest)
            if not m:
                break
            found = True
            tail = m.group(1)
            nxt = INVOCATION.search(tail)
            body = tail[: nxt.start()] if nxt else tail
            out.append(SEPARATORS.split(body)[0].strip())
            rest = tail[nxt.start():] if nxt else ""
        if not found and is_span:
            b = BARE.match(chunk)
            if b:
                out.append(SEPARATORS.split(b.group(1))[0].strip())
    return out


def flag_problems(text: str, where: str) -> list[str]:
    """Each invocation's command, subcommand and `--flags`, checked against the parser."""
    out = []
    for inv in invocations(text):
        tokens = inv.replace("\\|", "|").split()
        p, name, i = parser(), "scc-net", 0
        while i < len(tokens):
            subs = subcommands(p)
            word = tokens[i].strip("[]()")
            if word.startswith("<"):  # a placeholder: `scc-net <command> --help`
                p = None
                break
            if not subs or word.startswith("-"):
                break
            if word not in subs:
                out.append(f"{where}: `{name} {inv if name == 'scc-net' else word}`: no such command "
                           f"(one of {', '.join(subs)})")
                p = None
                break
            p, name, i = subs[word], f"{name} {word}", i + 1
        if p is None:
            continue
        known = flags(p)
        for flag in re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", " ".join(tokens[i:])):
            if flag not in known:
                out.append(f"{where}: `{name} {flag}`: no such flag (`{name} --help` has {', '.join(sorted(known))})")
    return out


# ---------------------------------------------------------------- the tests


def test_readme_is_short_and_starts_with_the_setup_commands():
    lines = README.read_text().split("\n")
    assert len(lines) - (lines[-1] == "") <= README_MAX_LINES, f"README.md has {len(lines)} lines"
    assert lines[0] == "# scc-net"
    body = [line for line in lines[1:] if line.strip()]
    assert tuple(body[:2]) == SETUP, "README.md must start with the two set-up commands, unchanged"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_relative_links_point_to_files_that_exist(page):
    assert link_problems(page) == []


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_command_and_flag_shown_exists(page):
    assert flag_problems(page.read_text(), page.name) == []


def test_the_docs_show_commands_at_all():
    """The check above finds what it checks: the README's quick start and cli.md's examples."""
    assert len(invocations(README.read_text())) >= 10
    assert any(inv.startswith("train codec") for inv in invocations(CLI_DOC.read_text()))


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_repository_paths_named_exist(page):
    """`scc_net/...`, `services/...`, `tests/...`, `bench/...`, `docs/...` in code: files or folders that exist
    (patterns with <placeholders>, {a,b} or * are left out)."""
    code, spans, _ = split_markdown(page.read_text())
    missing = set()
    for m in re.finditer(r"(?<![\w./~-])((?:scc_net|services|tests|bench|docs)/[\w./-]*)(.?)", "\n".join(code + spans)):
        token = m.group(1).rstrip(".")
        if m.group(2) in ("{", "<", "*"):
            continue
        if not (ROOT / token).exists():
            missing.add(token)
    assert not missing, f"{page.name} names paths that do not exist: {sorted(missing)}"


def test_cli_reference_lists_every_flag_of_every_command():
    sections = dict(re.findall(r"^## (scc-net [^\n]*)\n(.*?)(?=^## |\Z)", CLI_DOC.read_text(), re.S | re.M))
    missing = []
    for name, p in all_parsers().items():
        own = flags(p) - {"--help"}
        if name == "scc-net" or not own:
            continue
        body = sections.get(name)
        if body is None:
            missing.append(f"no section '## {name}'")
            continue
        listed = set(re.findall(r"^\| `(--[a-z][a-z0-9-]*)", body, re.M))
        missing += [f"{name} {f}" for f in sorted(own - listed)]
    assert missing == [], f"docs/cli.md does not list: {missing}"


def test_a_doc_naming_a_removed_flag_fails():
    """What the checks catch: a flag the command does not have (in a code block, a code span, a continued line),
    an unknown command or subcommand, and a link to a missing file or heading."""
    doc = "\n".join([
        "Run `scc-net sim --scenario paper-single --no-such-flag` or",
        "",
        "    scc-net run --budget 4 \\",
        "        --removed-flag 3      # a comment with --not-checked",
        "    scc-net frobnicate --x",
        "",
        "```",
        "scc-net train codecs --arch gru",
        "scc-net train codec --arch gru --init kae",
        "```",
        "and `view --wbe`, `replay --verify`, `scc-net reproduce compression --out DIR`.",
        "[gone](no-such-page.md), [here](#nowhere), [ok](#a-heading)",
        "",
        "## A heading",
    ])
    problems = flag_problems(doc, "doc")
    assert len(problems) == 5, problems
    for bad in ("scc-net sim --no-such-flag", "scc-net run --removed-flag", "frobnicate", "codecs",
                "scc-net view --wbe"):
        assert any(bad in p for p in problems), (bad, problems)
    links = link_problems(README, doc)
    assert len(links) == 2 and "no-such-page.md" in links[0] and "#nowhere" in links[1], links
