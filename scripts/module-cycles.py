#!/usr/bin/env python3
"""Fails when the modules of a crate import each other in a cycle.

For every crate under crates/, each source file is a module (`a/b.rs` and `a/b/mod.rs` are
`a::b`). Every `crate::x::y` and `super::…` path in a file (use declarations and inline paths;
`#[cfg(test)]` blocks included, since a test module is part of its file) is resolved to the
module it names. Two graphs are checked for cycles (Tarjan's strongly connected components):
  - between the crate's top-level modules (`algorithm`, `trainer`, `server`, …), and
  - between sibling files of each folder (`algorithm::impala` → `algorithm::on_policy`, …).
A module's own children and its `mod.rs` re-exports do not count as cycles with it.
Usage: scripts/module-cycles.py [crates/…] (default: every crate). Exit 1 on a cycle.
"""
import pathlib
import re
import sys

PATH = re.compile(r"\b(crate|super(?:::super)*)((?:::[A-Za-z_][A-Za-z0-9_]*)+)")
USE_GROUP = re.compile(r"\buse\s+(crate|super(?:::super)*)::\{([^;]*)\};", re.S)


def module_of(src: pathlib.Path, f: pathlib.Path):
    parts = list(f.relative_to(src).with_suffix("").parts)
    if parts[-1] in ("mod", "lib", "main"):
        parts = parts[:-1]
    if parts and parts[0] == "bin":
        return None
    return tuple(parts)


def resolve(mod, head, tail, modules):
    if head == "crate":
        base = ()
    else:
        ups = head.count("super")
        base = mod[: len(mod) - ups] if ups <= len(mod) else ()
    segs = [s for s in tail.split("::") if s]
    path = base + tuple(segs)
    # The longest prefix that is a module.
    for n in range(len(path), -1, -1):
        if path[:n] in modules:
            return path[:n]
    return None


def sccs(graph):
    index, low, stack, on, out, counter = {}, {}, [], set(), [], [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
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
                out.append(comp)

    for v in list(graph):
        if v not in index:
            visit(v)
    return out


def check(crate: pathlib.Path) -> bool:
    src = crate / "src"
    files = {}
    for f in src.rglob("*.rs"):
        m = module_of(src, f)
        if m is not None:
            files[m] = f.read_text()
    modules = set(files)
    edges = set()
    for m, text in files.items():
        refs = [(h, t) for h, t in PATH.findall(text)]
        for h, body in USE_GROUP.findall(text):
            for item in re.split(r",(?![^{]*\})", body):
                name = item.strip().split("::")[0].split(" ")[0].strip("{} ")
                if name and name not in ("self", "*"):
                    refs.append((h, "::" + name))
        for h, t in refs:
            target = resolve(m, h, t, modules)
            if target is not None and target != m:
                edges.add((m, target))
    ok = True
    # Top level.
    top = {}
    for a, b in edges:
        if a and b and a[0] != b[0]:
            top.setdefault(a[0], set()).add(b[0])
    for comp in sccs(top):
        print(f"{crate}: cycle between top-level modules: {' ↔ '.join(sorted(comp))}")
        ok = False
    # Siblings of each folder.
    sib = {}
    for a, b in edges:
        n = min(len(a), len(b))
        k = 0
        while k < n and a[k] == b[k]:
            k += 1
        if k < len(a) and k < len(b) and a[:k] == b[:k]:
            # a and b below a common parent a[:k]: compare the children they sit in.
            ca, cb = a[: k + 1], b[: k + 1]
            if ca != cb:
                sib.setdefault(ca, set()).add(cb)
    for comp in sccs(sib):
        print(f"{crate}: cycle between modules: {' ↔ '.join('::'.join(c) for c in sorted(comp))}")
        ok = False
    print(f"{crate}: {len(modules)} modules, {len(edges)} import edges, {'no cycle' if ok else 'CYCLES'}")
    return ok


def main():
    root = pathlib.Path(__file__).resolve().parent.parent
    crates = [pathlib.Path(a) for a in sys.argv[1:]] or sorted((root / "crates").iterdir())
    results = [check(c) for c in crates if (c / "src").is_dir()]
    sys.exit(0 if all(results) else 1)


if __name__ == "__main__":
    main()
