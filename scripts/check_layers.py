#!/usr/bin/env python3
"""The architecture test: reads every `crate::`/`super::`/`self::` path in core/ and app/,
builds the file-level import graph and fails on an import cycle between files or on an
arrow ARCHITECTURE.md forbids. A folder's `mod.rs` and its own children may import each
other (the folder is one room); everything else must form a DAG.

    python3 scripts/check_layers.py            # check, exit 1 on a violation
    python3 scripts/check_layers.py --graph    # also print every file's imports
"""
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
CRATES = {"core": ROOT / "core" / "src", "app": ROOT / "app" / "src"}

# (crate, importer prefix, imported prefix, why). A prefix matches a module path and its
# descendants; "" is the crate root (lib.rs/main.rs).
FORBIDDEN = [
    ("app", "commands::", "commands::", "a command never imports another command"),
    ("app", "", "commands::", "only cli.rs dispatches to commands"),
    ("core", "cpu", "nn", "cpu/ is beneath nn/"),
    ("core", "cpu", "encoders", "cpu/ is beneath the models"),
    ("core", "cpu", "policy", "cpu/ is beneath the models"),
    ("core", "nn", "encoders", "nn/ is beneath the models"),
    ("core", "nn", "policy", "nn/ is beneath the models"),
    ("core", "encoders", "policy", "the encoders never see the policy"),
]
# Only these rooms may name a foreign runtime (checked on `use` lines and paths).
EXCLUSIVE = [
    ("app", "pyo3", ("sim",), "only sim/ talks to Python"),
    ("app", "numpy", ("sim",), "only sim/ talks to Python"),
    ("app", "rerun", ("recording", "commands::bench::record"), "only recording/ talks to Rerun"),
]
EXEMPT = {"main", ""}  # the crate root declares modules; main.rs only dispatches


def strip(src: str) -> str:
    """Drops comments and string/char literals so paths inside them don't count."""
    token = re.compile(
        r"//[^\n]*|/\*.*?\*/|\br(#*)\".*?\"\1|b?\"(?:\\.|[^\"\\])*\"|'(?:\\.|[^'\\\n])'",
        re.S,
    )
    src = token.sub(lambda m: '""' if m.group(0)[:1] in 'rb"' else " ", src)
    return src


def modules(src_dir: Path) -> dict:
    """Module path ('a::b') → file, for every .rs file of a crate."""
    out = {}
    for f in src_dir.rglob("*.rs"):
        rel = f.relative_to(src_dir).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "mod":
            parts = parts[:-1]
        if parts in (["lib"], ["main"]):
            parts = [] if parts == ["lib"] else ["main"]
        out["::".join(parts)] = f
    return out


def expand(tree: str):
    """`a::{b, c::{d, e}}` → ['a::b', 'a::c::d', 'a::c::e']."""
    tree = re.sub(r"\s+", " ", tree)
    tree = re.sub(r"\s*(::|[{},])\s*", r"\1", tree).strip()
    depth, start = 0, None
    for i, ch in enumerate(tree):
        if ch == "{":
            if depth == 0:
                start = i
            depth += 1
        elif ch == "}":
            depth -= 1
            if depth == 0:
                prefix, inner, rest = tree[:start], tree[start + 1:i], tree[i + 1:]
                out = []
                for part in split_top(inner):
                    for sub in expand(part):
                        out.extend(expand(prefix + sub + rest) if rest else [prefix + sub])
                return out
    return [tree]


def split_top(s: str):
    parts, depth, cur = [], 0, ""
    for ch in s:
        if ch == "," and depth == 0:
            parts.append(cur)
            cur = ""
            continue
        depth += ch == "{"
        depth -= ch == "}"
        cur += ch
    if cur:
        parts.append(cur)
    return parts


def scopes(src: str, base: list):
    """Yields (module path of the enclosing inline `mod`, text) chunks of a file."""
    out, stack, depth, pos = [], [(base, -1)], 0, 0
    for m in re.finditer(r"\bmod\s+(\w+)\s*\{|[{}]", src):
        tok = m.group(0)
        out.append((stack[-1][0], src[pos:m.start()]))
        pos = m.end()
        if tok.startswith("mod"):
            stack.append((stack[-1][0] + [m.group(1)], depth))
            depth += 1
        elif tok == "{":
            depth += 1
        else:
            depth -= 1
            if len(stack) > 1 and stack[-1][1] == depth:
                stack.pop()
    out.append((stack[-1][0], src[pos:]))
    return out


def resolve(path: str, here: list, mods: dict):
    """An absolute module path of `path` as seen from module `here`, trimmed to a file."""
    parts = [p for p in path.split("::") if p]
    if not parts:
        return None
    if parts[0] == "crate":
        abs_parts = parts[1:]
    elif parts[0] in ("super", "self"):
        abs_parts = list(here)
        while parts and parts[0] in ("super", "self"):
            if parts.pop(0) == "super":
                abs_parts = abs_parts[:-1]
        abs_parts += parts
    else:
        return None
    for n in range(len(abs_parts), -1, -1):
        key = "::".join(abs_parts[:n])
        if key in mods:
            return key
    return None


def file_module(key: str, mods: dict):
    """The module whose file holds `key` (inline test modules belong to their file)."""
    parts = key.split("::") if key else []
    for n in range(len(parts), -1, -1):
        k = "::".join(parts[:n])
        if k in mods:
            return k
    return ""


def graph(crate: str, src_dir: Path):
    mods = modules(src_dir)
    edges = {m: set() for m in mods}
    foreign = {m: set() for m in mods}
    for mod, f in mods.items():
        src = strip(f.read_text())
        here0 = mod.split("::") if mod else []
        for here, text in scopes(src, here0):
            paths = []
            for u in re.finditer(r"\buse\s+([^;]+);", text):
                paths += expand(u.group(1))
                root = u.group(1).strip().split("::")[0]
                foreign[mod].add(root)
            paths += re.findall(r"\b((?:crate|super|self)(?:::\w+)+)", text)
            for name in ("pyo3", "numpy", "rerun"):
                if re.search(rf"\b{name}::", text):
                    foreign[mod].add(name)
            for p in paths:
                p = re.sub(r"\s+as\s+\w+$", "", p).strip().rstrip(":*")
                target = resolve(p, here, mods)
                if target is None:
                    continue
                target = file_module(target, mods)
                if target != mod:
                    edges[mod].add(target)
    return mods, edges, foreign


def same_room(a: str, b: str) -> bool:
    """A folder's mod.rs and its direct children form one room."""
    pa, pb = a.split("::"), b.split("::")
    return (pa[:-1] == pb) or (pb[:-1] == pa)


def cycles(edges: dict):
    """Strongly connected components with more than one file (Tarjan)."""
    index, low, on, stack, out, n = {}, {}, set(), [], [], [0]

    def visit(v):
        index[v] = low[v] = n[0]
        n[0] += 1
        stack.append(v)
        on.add(v)
        for w in edges[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in edges:
        if v not in index:
            visit(v)
    return out


def matches(mod: str, prefix: str) -> bool:
    if prefix == "":
        return mod in ("", "main")
    p = prefix.rstrip(":")
    return mod == p or mod.startswith(p + "::")


def check(crate: str, src_dir: Path, show: bool):
    mods, edges, foreign = graph(crate, src_dir)
    errors = []
    # A cycle counts unless each of its arrows stays inside one folder room.
    pruned = {a: {b for b in bs if not same_room(a, b)} for a, bs in edges.items()}
    for comp in cycles(pruned):
        errors.append(f"{crate}: import cycle between files: {', '.join(comp)}")
    for a, bs in edges.items():
        for b in bs:
            for c, src, dst, why in FORBIDDEN:
                if c != crate or not matches(a, src) or not matches(b, dst):
                    continue
                if src == dst and a.split("::")[:2] == b.split("::")[:2]:
                    continue  # inside one command's own folder
                errors.append(f"{crate}: {a} imports {b}: {why}")
    for a, names in foreign.items():
        for c, name, rooms, why in EXCLUSIVE:
            if c == crate and name in names and not any(matches(a, r) for r in rooms):
                errors.append(f"{crate}: {a} uses {name}: {why}")
    if crate == "app":
        top = ("cli", "main", "commands", "gui")
        for a, bs in edges.items():
            if a.split("::")[0] in top or a == "":
                continue
            for b in bs:
                if b.split("::")[0] in top:
                    errors.append(f"app: {a} imports {b}: the shared rooms sit beneath the commands, the GUI and the CLI")
    if crate == "core":
        for a, names in foreign.items():
            for name in ("pyo3", "rerun", "eframe", "egui", "slotscope"):
                if name in names:
                    errors.append(f"core: {a} uses {name}: core is pure computation")
    if show:
        for a in sorted(edges):
            print(f"{crate}/{a or '<root>'} -> {', '.join(sorted(edges[a])) or '-'}")
    return errors


def self_test():
    """The checker on a made-up tree: it must see a cycle, a command importing a command,
    a shared room importing a command and Python outside sim/ — and pass the clean tree."""
    import tempfile

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp)
        files = {
            "lib.rs": "pub mod commands; pub mod session; pub mod sim;",
            "commands/mod.rs": "pub mod a; pub mod b;",
            "commands/a.rs": "use crate::session::open;",
            "commands/b.rs": "use crate::sim::Sim;",
            "session.rs": "use crate::sim::Sim;\npub fn open() {}",
            "sim/mod.rs": "use pyo3::prelude::*;\npub struct Sim;",
        }
        for rel, text in files.items():
            (src / rel).parent.mkdir(parents=True, exist_ok=True)
            (src / rel).write_text(text)
        assert check("app", src, False) == [], check("app", src, False)
        (src / "commands/b.rs").write_text("use crate::commands::a::X; use crate::session::open;")
        (src / "session.rs").write_text(
            "use crate::commands::b::Y; // a comment naming crate::sim\nuse pyo3::Python;"
        )
        errs = check("app", src, False)
        want = ["import cycle", "a command never imports another command",
                "the shared rooms sit beneath", "only sim/ talks to Python"]
        missing = [w for w in want if not any(w in e for e in errs)]
        assert not missing, (missing, errs)
        assert not any("crate::sim" in e for e in errs), errs
    print("check_layers self-test: ok")


def main():
    if "--self-test" in sys.argv:
        return self_test()
    show = "--graph" in sys.argv
    errors = []
    for crate, src in CRATES.items():
        errors += check(crate, src, show)
    for e in errors:
        print(e)
    if errors:
        print(f"{len(errors)} layer violation(s): see ARCHITECTURE.md", file=sys.stderr)
        sys.exit(1)
    print("layers: no import cycle, no forbidden arrow")


if __name__ == "__main__":
    main()
