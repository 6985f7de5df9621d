#!/usr/bin/env python3
# Module cycles in src/, at every depth: for each module, a graph over its child modules with
# an edge c1 -> c2 when code inside c1 (outside its `#[cfg(test)] mod … { }` blocks and the
# test-only files) names something inside c2 (`use crate::…`, `crate::…` paths, `super::…`).
# Prints each cycle with the files that make its edges; exits 1 if there is one.
# Usage: tools/module-cycles.py [src]
import os, re, sys, itertools
root = sys.argv[1] if len(sys.argv) > 1 else 'src'
def modpath(f):
    rel = os.path.relpath(f, root)[:-3].split(os.sep)
    if rel[-1] in ('mod', 'lib', 'main'): rel = rel[:-1]
    return rel
files = [os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs if f.endswith('.rs')]
# tests-only files / #[cfg(test)] blocks are skipped roughly: strip from '#[cfg(test)]\nmod tests' on
def strip_tests(t):
    t = re.sub(r'//[^\n]*', '', t)
    m = re.search(r'#\[cfg\(test\)\]\s*(pub(\(\w+\))? )?mod \w+\s*\{', t)
    return t if not m else t[:m.start()]
def expand(prefix, body):
    # body of a use tree after 'crate::' ; returns list of paths
    out = []
    body = body.strip()
    m = re.match(r'^([\w:]*?)(?:::)?\{(.*)\}$', body, re.S)
    if m:
        pre = prefix + [p for p in m.group(1).split('::') if p]
        depth, cur, parts = 0, '', []
        for ch in m.group(2):
            if ch == '{': depth += 1
            if ch == '}': depth -= 1
            if ch == ',' and depth == 0: parts.append(cur); cur = ''
            else: cur += ch
        parts.append(cur)
        for p in parts:
            if p.strip(): out += expand(pre, p)
    else:
        out.append(prefix + [p for p in re.split(r'::', body.split(' as ')[0]) if p and p != 'self'])
    return out
edges = {}
for f in files:
    mp = modpath(f)
    if any(p in ('tests',) or p.endswith('_tests') for p in mp): continue
    t = strip_tests(open(f).read())
    refs = []
    for m in re.finditer(r'\buse\s+crate::(\{.*?\}|[\w:]+(?:::\{.*?\})?)\s*;', t, re.S):
        refs += expand([], m.group(1))
    for m in re.finditer(r'(?<!use )\bcrate::((?:\w+::)*\w+)', t):
        refs.append(m.group(1).split('::'))
    for m in re.finditer(r'\bsuper::((?:\w+::)*\w+)', t):
        base = mp[:-1] if not f.endswith('mod.rs') else mp[:-1]
        refs.append(base + m.group(1).split('::'))
    for r in refs:
        # common prefix -> siblings
        k = 0
        while k < min(len(mp), len(r)) and mp[k] == r[k]: k += 1
        if k < len(mp) and k < len(r):
            parent = tuple(mp[:k]); a, b = mp[k], r[k]
            edges.setdefault(parent, {}).setdefault(a, {}).setdefault(b, set()).add(os.path.relpath(f, root))
def sccs(g):
    idx, low, st, on, res, c = {}, {}, [], set(), [], [0]
    nodes = set(g) | {b for a in g for b in g[a]}
    def dfs(v):
        idx[v] = low[v] = c[0]; c[0] += 1; st.append(v); on.add(v)
        for w in g.get(v, {}):
            if w not in idx: dfs(w); low[v] = min(low[v], low[w])
            elif w in on: low[v] = min(low[v], idx[w])
        if low[v] == idx[v]:
            comp = []
            while True:
                w = st.pop(); on.discard(w); comp.append(w)
                if w == v: break
            if len(comp) > 1: res.append(comp)
    for v in nodes:
        if v not in idx: dfs(v)
    return res
found = 0
for parent, g in sorted(edges.items()):
    for comp in sccs(g):
        found += 1
        print('cycle in', '::'.join(('crate',) + parent), ':', ' <-> '.join(sorted(comp)))
        for a in comp:
            for b in comp:
                if b in g.get(a, {}): print('   ', a, '->', b, 'in', sorted(g[a][b])[:4])
print(found, 'cycles')
sys.exit(1 if found else 0)
