"""The kernels of :func:`~rig.decode.components.fill_holes`.

One kernel, :func:`_fill_holes`, finds in each row the pixels where a hole may start and fills each
hole in steps: its search (:func:`_search_hole`), its pieces (:func:`_find_pieces`), their links
(:func:`_link_pieces`), the decision (:func:`_refuse_ways_out`, then :func:`_decide_one` or
:func:`_decide_pieces`) and the commit of the kept pieces (:func:`_commit`). Its arrays come in groups:
the per-pixel inputs (:class:`_Pixels`), the components it reads and writes (:class:`_Components`),
the settings (:class:`_Rules`) and the work arrays (:class:`_Work`: per pixel, per member of the hole,
per piece, per link).

The steps, which run once per hole and take arrays, are functions of their own marked
``forceinline`` rather than ``inline="always"``: numba compiles and optimizes each on its own, where
the reference counts of the arrays it binds cancel out, and LLVM then inlines it into the kernel. Had
they been inlined into the kernel's numba IR, every call would bind its arrays again, and LLVM's
reference-count pruning can't remove those increments and decrements across the steps' branches and
loops (atomic operations on every array at every hole, a quarter of the kernel's time). Helpers that
take scalars, or that run inside a step on the step's own arrays, are ``inline="always"``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba
import numpy as np

from rig.decode._kernels import trailing_zeros
from rig.decode.components._sweep import _clear_word_ends
from rig.decode.unwrap import _UNREL  # the unwrapping's code of an unreliable edge

_TWO_PI = 2 * math.pi
_TARGET = -1  # piece index of the anchored component in the links of fill_holes
_BLOCKING = 0  # kinds of component in fill_holes
_ANCHORED = 1
_FILLABLE = 2
_OPEN = 0  # piece states of fill_holes
_KEPT = 1
_REFUSED = 2


class _Pixels(NamedTuple):
    """fill_holes' per-pixel inputs: flat (N,) views of its padded (height, width) arrays, read only."""

    phi: np.ndarray  # float32, wrapped phase, rad
    avg: np.ndarray  # float32, average intensity A, DN
    qbin: np.ndarray  # uint8, the unwrapping's reliability bucket (255: not reliable)
    usable: np.ndarray  # uint8, usable fringes
    kr: np.ndarray  # int8, order step to the pixel on the right (_UNREL: an edge the unwrapping distrusts)
    kd: np.ndarray  # int8, order step to the pixel below
    near: np.ndarray  # uint8, near a phase cut (may see two surfaces)
    height: int  # rows of the padded arrays
    width: int  # their row length


class _Components(NamedTuple):
    """The components: per pixel (flat (N,) int32 views that fill_holes writes) and per component."""

    comp: np.ndarray  # component of each pixel (0: none)
    order: np.ndarray  # fringe order of each pixel in its component's frame
    kind: np.ndarray  # (n_components + 1,) uint8: _ANCHORED, _FILLABLE (index 0 too) or _BLOCKING
    frame: np.ndarray  # (n_components + 1,) int64, fringe-order offset of each anchored component


class _Rules(NamedTuple):
    """fill_holes' settings (see there)."""

    min_dn: float
    max_jump: float
    ordering: int
    max_hole: int
    min_links: int
    max_blob: int  # the largest blob of unreliable pixels that is an island
    multi: bool  # a hole may touch several anchored components (fill_holes' offsets given)
    edge_links: int
    dark_links: int
    between_links: int
    strong_links: int


class _Members(NamedTuple):
    """Per member k of the hole being filled (capacity cap members)."""

    pixel: np.ndarray  # (cap,) int32, its pixel
    nbr: np.ndarray  # (4 cap,) int32, at 4 k + t: the member beside it in direction t (-1: none)
    piece: np.ndarray  # (cap,) int32, its piece
    rel: np.ndarray  # (cap,) int32, its order in its piece's frame
    around: np.ndarray  # (cap,) uint8, bit t: an anchored pixel beside it in direction t


class _Pieces(NamedTuple):
    """Per piece of the hole being filled, (cap,) each."""

    state: np.ndarray  # int8, _OPEN, _KEPT or _REFUSED
    witness: np.ndarray  # uint8, its own frame is consistent (its links can be checked)
    n_dark: np.ndarray  # int32, its edges to pixels darker than min_dn (nothing there)
    n_open: np.ndarray  # int32, its edges to usable, unreliable pixels that are no island
    n_target: np.ndarray  # int32, its links to the target
    n_reliable: np.ndarray  # int32, those of them across an edge the unwrapping trusts
    offset: np.ndarray  # int32, order in the target's frame - order in the piece's
    sources: np.ndarray  # uint8, per kept piece: how many sources (target, kept pieces) gave its offset


class _Links(NamedTuple):
    """The links of the pieces, (4 cap,) int32 each: offset[a] = offset[b] + d (offset[_TARGET] = 0)."""

    a: np.ndarray
    b: np.ndarray  # _TARGET: the anchored component
    d: np.ndarray


class _Csr(NamedTuple):
    """:func:`_decide_pieces`' work arrays: the links of each piece (both ends) as CSR, a queue of pieces."""

    start: np.ndarray  # (cap + 1,) int32
    fill: np.ndarray  # (cap,) int32
    other: np.ndarray  # (8 cap,) int32, per link of each piece: the piece at its other end
    d: np.ndarray  # (8 cap,) int64, the offset of the piece minus that of the other (theirs: 0)
    queue: np.ndarray  # (cap,) int32, pieces to decide (circular)
    queued: np.ndarray  # (cap,) uint8


class _Work(NamedTuple):
    """fill_holes' work arrays."""

    hole: np.ndarray  # (N,) int32 per pixel: the number of a hole's member (its hole's numbers are
    # consecutive from the hole's base), -b in blob b of unreliable pixels, 0 elsewhere
    stack: np.ndarray  # (N,) int32
    enclosed: np.ndarray  # (cap + 1,) uint8, per blob of unreliable pixels: an island
    members: _Members
    pieces: _Pieces
    links: _Links
    csr: _Csr


@numba.njit(inline="always", cache=True, nogil=True)
def _work(hole, stack, members):
    """:class:`_Work` over the caller's ``hole``, ``stack`` and ``members`` (its capacity cap)."""
    cap = members.size
    mem = _Members(members, np.empty(4 * cap, np.int32), np.empty(cap, np.int32), np.empty(cap, np.int32),
                   np.empty(cap, np.uint8))
    pieces = _Pieces(np.empty(cap, np.int8), np.empty(cap, np.uint8), np.empty(cap, np.int32),
                     np.empty(cap, np.int32), np.empty(cap, np.int32), np.empty(cap, np.int32),
                     np.empty(cap, np.int32), np.empty(cap, np.uint8))
    links = _Links(np.empty(4 * cap, np.int32), np.empty(4 * cap, np.int32), np.empty(4 * cap, np.int32))
    csr = _Csr(np.empty(cap + 1, np.int32), np.empty(cap, np.int32), np.empty(8 * cap, np.int32),
               np.empty(8 * cap, np.int64), np.empty(cap, np.int32), np.empty(cap, np.uint8))
    return _Work(hole, stack, np.zeros(cap + 1, np.uint8), mem, pieces, links, csr)


@numba.njit(inline="always", cache=True, nogil=True)
def _step_order(pf, p, q, max_jump, ordering, sgn):
    """Order of q minus order of p across the edge p -> q from the wrapped step (``sgn`` +1: q is right
    of p, -1: left, 0: along a column); _UNREL when the step is too large or against the ordering."""
    d = pf[q] - pf[p]
    m = math.floor(d / _TWO_PI + 0.5)
    d = d - _TWO_PI * m
    if abs(d) > max_jump or (ordering != 0 and sgn != 0 and d * ordering * sgn < -0.1):
        return _UNREL
    return -m  # = floor((pf[p] + d - pf[q]) / 2 pi + 0.5): pf[p] + d - pf[q] is -2 pi m but for rounding


@numba.njit(forceinline=True, cache=True, nogil=True)
def _blob_enclosed(q0, mark, hole, stack, floor, cf, qf, uf, members, base, size, target, wp, max_blob):
    """Mark the 4-connected blob of usable, unreliable, unlabelled pixels at q0 with ``mark`` (< 0) in
    ``hole``; 1 when it has at most ``max_blob`` pixels and every pixel around it is a member of the
    hole (numbered from ``base``) or of the ``target`` component, else 0. Uses the top of ``stack``,
    above index ``floor`` (0 when it would reach it)."""
    n = stack.size
    if n - 1 <= floor:
        return 0
    hole[q0] = mark
    stack[n - 1] = q0
    depth = 1
    count = 1
    ok = 1
    while depth > 0:
        depth -= 1
        p = stack[n - 1 - depth]
        for t in range(4):
            q = p + 1 if t == 0 else (p - 1 if t == 1 else (p + wp if t == 2 else p - wp))
            if cf[q] == target:
                continue
            if cf[q] == 0 and qf[q] == 255 and uf[q] != 0:  # (usable: inside the row spans, hole is fresh)
                if hole[q] == mark:
                    continue
                if hole[q] == 0 and count < max_blob and n - 2 - depth > floor:
                    hole[q] = mark
                    count += 1
                    stack[n - 1 - depth] = q
                    depth += 1
                    continue
                ok = 0  # too large (or met another blob: none can, they are marked whole)
                continue
            kq = hole[q] - base
            if not (0 <= kq < size and members[kq] == q):
                ok = 0  # something else beside it: the silhouette, another surface, a cut
    return ok


@numba.njit(forceinline=True, cache=True, nogil=True)
def _search_hole(p0, g, px, cm, work, multi):
    """The hole at p0 (a seed in no hole yet): the 4-connected reliable pixels off the phase cuts outside
    every component or in an open one. Its members get the numbers g + 1 (its ``base``), g + 2, ... in
    ``work.hole``, their pixels and the members beside each (-1: none) go to ``work.members`` (as far as
    they fit: a larger hole is only marked). Returns (the last number given, base, size, the component
    it meets first (0: none), whether it meets that one alone, or with ``multi`` only anchored ones
    (ok), whether it meets two anchored ones)."""
    hole, stack = work.hole, work.stack
    members, nbr = work.members.pixel, work.members.nbr
    cf, kind = cm.comp, cm.kind
    qf, nf, wp = px.qbin, px.near, px.width
    cap = members.size
    g += 1
    base = g
    hole[p0] = g
    members[0] = p0
    size = 1
    top = 0
    stack[top] = p0
    top += 1
    target = 0
    ok = True
    between = False  # touches anchored components of two surfaces (the face and a neck behind a shadow)
    while top > 0:
        top -= 1
        p = stack[top]
        at = 4 * min(hole[p] - base, cap - 1)  # (the members beside each are noted; a hole too large is skipped)
        for t in range(4):
            q = p + 1 if t == 0 else (p - 1 if t == 1 else (p + wp if t == 2 else p - wp))
            c = cf[q]
            kq = -1
            if kind[c] != _FILLABLE:
                if target == 0:
                    target = c
                if kind[c] != _ANCHORED or (c != target and not multi):
                    ok = False  # touches two components, or one without fringe order
                elif c != target:
                    between = True
            elif qf[q] != 255 and nf[q] == 0:
                if hole[q] == 0:
                    g += 1
                    hole[q] = g
                    kq = size
                    if size < cap:
                        members[size] = q
                    size += 1
                    stack[top] = q
                    top += 1
                else:
                    kq = hole[q] - base
                    if not (0 <= kq < size and kq < cap and members[kq] == q):
                        kq = -1  # (hole holds stale numbers outside the usable pixels)
            nbr[at + t] = kq
    return g, base, size, target, ok, between


@numba.njit(forceinline=True, cache=True, nogil=True)
def _find_pieces(base, size, target, n_blobs, px, cm, work, rules):
    """The hole's pieces: its members joined by the unwrapping's reliable edges, each ordered in its own
    frame (``work.members.piece``, ``.rel``). On the way, what lies beside each member is noted for the
    links: the anchored pixels (``work.members.around``), and per piece its edges to ways out (darkness;
    unreliable pixels that are no island). A piece with a residue, or whose orders disagree with an edge
    inside it, is refused. Returns (the number of pieces, n_blobs)."""
    hole, stack, enclosed = work.hole, work.stack, work.enclosed
    members, nbr, piece, rel = work.members.pixel, work.members.nbr, work.members.piece, work.members.rel
    around = work.members.around
    state, witness, n_dark, n_open = work.pieces.state, work.pieces.witness, work.pieces.n_dark, work.pieces.n_open
    n_target, n_reliable = work.pieces.n_target, work.pieces.n_reliable
    cf, kind = cm.comp, cm.kind
    af, qf, uf, krf, kdf, wp = px.avg, px.qbin, px.usable, px.kr, px.kd, px.width
    min_dn = rules.min_dn
    cap = members.size
    # is any member darker than min_dn (then the edges between members count as edges to darkness)?
    dark_members = False
    for k in range(size):
        p = members[k]
        dark_members |= (cf[p] == 0) & (af[p] < min_dn)
    for k in range(size):
        piece[k] = -1
    n_pieces = 0
    for k0 in range(size):
        if piece[k0] >= 0:
            continue
        pc = n_pieces
        n_pieces += 1
        state[pc] = _OPEN
        witness[pc] = 1
        n_dark[pc] = 0
        n_open[pc] = 0
        n_target[pc] = 0
        n_reliable[pc] = 0
        piece[k0] = pc
        rel[k0] = 0
        top = 0
        stack[top] = k0
        top += 1
        while top > 0:
            top -= 1
            k = stack[top]
            p = members[k]
            rp = rel[k]
            nb = 0
            for t in range(4):
                if t == 0:
                    q = p + 1
                    st = krf[p]
                elif t == 1:
                    q = p - 1
                    st = krf[q]
                elif t == 2:
                    q = p + wp
                    st = kdf[p]
                else:
                    q = p - wp
                    st = kdf[q]
                kq = nbr[4 * k + t]
                if kq >= 0:  # a member: across a reliable edge, the piece's
                    oq = rp + (st if t == 0 or t == 2 else -st)
                    if st != _UNREL and piece[kq] < 0:
                        piece[kq] = pc
                        rel[kq] = oq
                        stack[top] = kq
                        top += 1
                    elif st != _UNREL and rel[kq] != oq:
                        state[pc] = _REFUSED  # a residue inside the piece
                        witness[pc] = 0
                    if dark_members and cf[q] == 0 and af[q] < min_dn:
                        n_dark[pc] += 1
                    continue
                c = cf[q]
                if c != 0:
                    if kind[c] == _ANCHORED:
                        nb |= 1 << t
                    continue
                if af[q] < min_dn:
                    n_dark[pc] += 1  # beside nothing (a silhouette): it may reach another surface
                    continue
                if qf[q] != 255 or uf[q] == 0:
                    continue
                # beside a usable pixel of a steep or broken phase: the piece may reach another surface there,
                # unless that pixel's blob is an island inside this hole and the component (a crease, the line
                # of the lips)
                if hole[q] == 0 and n_blobs < cap:
                    n_blobs += 1
                    enclosed[n_blobs] = _blob_enclosed(q, -n_blobs, hole, stack, top, cf, qf, uf, members, base,
                                                       size, target, wp, rules.max_blob)
                if hole[q] >= 0 or enclosed[-hole[q]] == 0:
                    n_open[pc] += 1
            around[k] = nb
    return n_pieces, n_blobs


@numba.njit(forceinline=True, cache=True, nogil=True)
def _link_pieces(size, target, px, cm, work, rules):
    """The links (``work.links``): every edge from a piece to the target (or, with ``rules.multi``,
    another anchored component, in the target's frame) or to another piece whose wrapped step is small
    (and along rows not against the ordering), with each piece's links to the target counted (and those
    across an edge the unwrapping trusts); inside a piece such an edge must agree with its orders (else
    the piece is refused). Returns the number of links."""
    members, nbr, piece, rel = work.members.pixel, work.members.nbr, work.members.piece, work.members.rel
    around = work.members.around
    link_a, link_b, link_d = work.links.a, work.links.b, work.links.d
    state, witness, n_target = work.pieces.state, work.pieces.witness, work.pieces.n_target
    n_reliable = work.pieces.n_reliable
    cf, of, frame = cm.comp, cm.order, cm.frame
    pf, krf, kdf, wp = px.phi, px.kr, px.kd, px.width
    max_jump, ordering = rules.max_jump, rules.ordering
    n_links = 0
    frame_t = frame[target]
    for k in range(size):
        nb = around[k]
        p = members[k]
        a = piece[k]
        rk = rel[k]
        for t in range(4):
            if nb & (1 << t):  # the target (or, with frame, another anchored one)
                q = p + 1 if t == 0 else (p - 1 if t == 1 else (p + wp if t == 2 else p - wp))
                s = _step_order(pf, p, q, max_jump, ordering, 1 if t == 0 else (-1 if t == 1 else 0))
                if s != _UNREL:
                    link_a[n_links] = a
                    link_b[n_links] = _TARGET
                    n_target[a] += 1
                    # no jump, ordering or shading step (a shading step may be a depth step of a whole
                    # fringe: the jaw line over the neck)
                    st = krf[p] if t == 0 else (krf[q] if t == 1 else (kdf[p] if t == 2 else kdf[q]))
                    if st != _UNREL:
                        n_reliable[a] += 1
                    link_d[n_links] = of[q] + frame[cf[q]] - frame_t - rk - s
                    n_links += 1
            elif (t == 0 or t == 2) and nbr[4 * k + t] >= 0:  # each edge between members once
                q = p + 1 if t == 0 else p + wp
                s = _step_order(pf, p, q, max_jump, ordering, 1 if t == 0 else 0)
                if s == _UNREL:
                    continue
                kq = nbr[4 * k + t]
                b = piece[kq]
                if b == a:
                    if rel[kq] - rk != s:
                        state[a] = _REFUSED
                        witness[a] = 0
                    continue
                link_a[n_links] = a
                link_b[n_links] = b
                link_d[n_links] = rel[kq] - rk - s
                n_links += 1
    return n_links


@numba.njit(inline="always", cache=True, nogil=True)
def _reliable_needed(edge_links, dark_links, n_open, n_dark):
    """Reliable links to the anchored components that a piece beside a way to another surface needs
    (``n_open`` edges to unreliable pixels that are no island, ``n_dark`` to pixels without light): at
    least ``edge_links`` / ``dark_links``, and at least as many as such edges; 0 elsewhere."""
    need = 0
    if n_open > 0:
        need = max(edge_links, n_open)
    if n_dark > 0:
        need = max(need, max(dark_links, n_dark))
    return need


@numba.njit(forceinline=True, cache=True, nogil=True)
def _refuse_ways_out(n_pieces, between, pieces, rules):
    """Refuse each piece beside a way out without enough reliable links (a doubtful place: the pieces
    beside it then need two sources). Between two surfaces (``between``) a piece beside a way out may
    span both (a reliable-looking path through the dim crease under the jaw): it needs more links."""
    state, n_reliable, n_open, n_dark = pieces.state, pieces.n_reliable, pieces.n_open, pieces.n_dark
    open_links = max(rules.edge_links, rules.between_links) if between else rules.edge_links
    out_links = max(rules.dark_links, rules.between_links) if between else rules.dark_links
    for pc in range(n_pieces):
        if n_reliable[pc] < _reliable_needed(open_links, out_links, n_open[pc], n_dark[pc]):
            state[pc] = _REFUSED


@numba.njit(forceinline=True, cache=True, nogil=True)
def _decide_one(n_links, links, pieces, min_links):
    """The decision for a hole of one piece (most holes), whose links all go to the target: what
    :func:`_decide_pieces` comes to for it, keeping it when it is open and has at least ``min_links``
    links, all with one offset."""
    link_d = links.d
    state = pieces.state
    keep = state[0] == _OPEN and n_links >= min_links
    if keep:
        value = link_d[0]
        for e in range(1, n_links):
            if link_d[e] != value:
                keep = False
                break
        if keep:
            state[0] = _KEPT
            pieces.offset[0] = value


@numba.njit(inline="always", cache=True, nogil=True)
def _implied(pc, start, csr_other, csr_d, state, offset):
    """The offsets that the target and the kept pieces imply for piece pc through its links (at
    ``start[pc]`` .. ``start[pc + 1]`` of the CSR: the piece at the other end, ``csr_other``, and the
    offset of pc minus that of the other, ``csr_d``): (how many, the first, whether they all agree, how
    many sources give them (0, 1 or 2: more), whether pc is linked to a refused piece)."""
    n_known = 0
    value = 0
    agree = True
    first = -2
    n_sources = 0
    beside_refused = False
    for x in range(start[pc], start[pc + 1]):
        other = csr_other[x]
        if other == _TARGET:
            v = csr_d[x]
        else:
            so = state[other]
            if so == _REFUSED:
                beside_refused = True
            if so != _KEPT:
                continue
            v = offset[other] + csr_d[x]
        if n_known == 0:
            value = v
        elif v != value:
            agree = False
        n_known += 1
        if n_sources == 0:
            first = other
            n_sources = 1
        elif other != first:
            n_sources = 2
    return n_known, value, agree, n_sources, beside_refused


@numba.njit(forceinline=True, cache=True, nogil=True)
def _csr_of_links(n_pieces, n_links, links, csr):
    """The links of each piece, both ends, as CSR in ``csr`` (``start``, ``other``, ``d``)."""
    link_a, link_b, link_d = links.a, links.b, links.d
    start, fill, csr_other, csr_d = csr.start, csr.fill, csr.other, csr.d
    for pc in range(n_pieces + 1):
        start[pc] = 0
    for e in range(n_links):
        start[link_a[e] + 1] += 1
        if link_b[e] >= 0:
            start[link_b[e] + 1] += 1
    for pc in range(n_pieces):
        start[pc + 1] += start[pc]
        fill[pc] = start[pc]
    for e in range(n_links):
        a = link_a[e]
        b = link_b[e]
        csr_other[fill[a]] = b
        csr_d[fill[a]] = link_d[e]
        fill[a] += 1
        if b >= 0:
            csr_other[fill[b]] = a
            csr_d[fill[b]] = -np.int64(link_d[e])
            fill[b] += 1


@numba.njit(forceinline=True, cache=True, nogil=True)
def _keep_breadth_first(n_pieces, n_touching, touching, pieces, csr, min_links):
    """Decide the open pieces breadth first from the ``n_touching`` pieces that touch the target
    (``touching``): a piece is kept when at least ``min_links`` links to the target and to kept pieces
    give one offset; one that gets two is refused."""
    state, offset, sources = pieces.state, pieces.offset, pieces.sources
    start, csr_other, csr_d, queue, queued = csr.start, csr.other, csr.d, csr.queue, csr.queued
    head = 0
    n_queued = 0
    for pc in range(n_pieces):
        if state[pc] == _KEPT:
            state[pc] = _OPEN
        queued[pc] = 0
    for x in range(n_touching):
        a = touching[x]
        if state[a] == _OPEN:
            queue[n_queued] = a  # (head is 0 here)
            queued[a] = 1
            n_queued += 1
    while n_queued > 0:
        pc = queue[head]
        head = head + 1 if head + 1 < n_pieces else 0
        n_queued -= 1
        queued[pc] = 0
        if state[pc] != _OPEN:
            continue
        n_known, value, agree, n_src, _ = _implied(pc, start, csr_other, csr_d, state, offset)
        if not agree:
            state[pc] = _REFUSED
        elif n_known >= min_links:
            state[pc] = _KEPT
            offset[pc] = value
            sources[pc] = n_src
            for x in range(start[pc], start[pc + 1]):
                other = csr_other[x]
                if other != _TARGET and state[other] == _OPEN and queued[other] == 0:
                    tail = head + n_queued
                    queue[tail - n_pieces if tail >= n_pieces else tail] = other
                    queued[other] = 1
                    n_queued += 1


@numba.njit(forceinline=True, cache=True, nogil=True)
def _refuse_conflicts(n_pieces, n_links, links, pieces, csr, strong_links):
    """The checks of the kept pieces, each of which refuses at least one kept piece when it fails.
    Returns whether any failed."""
    link_a, link_b, link_d = links.a, links.b, links.d
    state, offset = pieces.state, pieces.offset
    start, csr_other, csr_d = csr.start, csr.other, csr.d
    conflict = False
    # every link between kept pieces and the target must agree
    for e in range(n_links):
        a = link_a[e]
        b = link_b[e]
        if state[a] != _KEPT or (b != _TARGET and state[b] != _KEPT):
            continue
        if offset[a] != (0 if b == _TARGET else offset[b]) + link_d[e]:
            conflict = True
            state[a] = _REFUSED
            if b != _TARGET:
                state[b] = _REFUSED
    # a refused piece with a consistent frame is a witness: the target and the kept pieces
    # around it must imply one offset for it (two mean a wrong link among theirs)
    for pc in range(n_pieces):
        if state[pc] != _REFUSED or pieces.witness[pc] == 0:
            continue
        n_known, value, agree, _, _ = _implied(pc, start, csr_other, csr_d, state, offset)
        if agree:
            continue
        for x in range(start[pc], start[pc + 1]):
            other = csr_other[x]
            if other != _TARGET and state[other] == _KEPT:
                state[other] = _REFUSED
                conflict = True
    # beside a refused piece (a doubtful place), a piece needs the word of two sources
    for pc in range(n_pieces):
        if state[pc] == _KEPT and pieces.sources[pc] < 2 and pieces.n_target[pc] < strong_links:
            _, _, _, _, beside = _implied(pc, start, csr_other, csr_d, state, offset)
            if beside:
                state[pc] = _REFUSED
                conflict = True
    return conflict


@numba.njit(forceinline=True, cache=True, nogil=True)
def _decide_pieces(n_pieces, n_links, links, pieces, csr, min_links, strong_links):
    """The decision for a hole of several pieces, in ``pieces.state`` (_KEPT or _REFUSED, from _OPEN)
    and ``pieces.offset``, from their links (``links``; ``csr``: work arrays). The pieces are kept
    breadth first from those that touch the target, then checked; after a failed check (which refuses
    at least one kept piece, so this ends) they are decided again."""
    link_a, link_b = links.a, links.b
    queued = csr.queued
    _csr_of_links(n_pieces, n_links, links, csr)
    # the pieces that touch the target, in the order of their first links to it
    touching = csr.fill  # (free after the CSR)
    n_touching = 0
    for pc in range(n_pieces):
        queued[pc] = 0
    for e in range(n_links):
        a = link_a[e]
        if link_b[e] == _TARGET and queued[a] == 0:
            touching[n_touching] = a
            queued[a] = 1
            n_touching += 1
    conflict = True
    while conflict:
        _keep_breadth_first(n_pieces, n_touching, touching, pieces, csr, min_links)
        conflict = _refuse_conflicts(n_pieces, n_links, links, pieces, csr, strong_links)


@numba.njit(forceinline=True, cache=True, nogil=True)
def _commit(size, target, cm, members, pieces):
    """Give the members of the kept pieces the target's label and their order in its frame. Returns how
    many."""
    cf, of = cm.comp, cm.order
    member_pixel, piece, rel = members.pixel, members.piece, members.rel
    state, offset = pieces.state, pieces.offset
    n = 0
    for k in range(size):
        if state[piece[k]] == _KEPT:
            p = member_pixel[k]
            cf[p] = target
            of[p] = rel[k] + offset[piece[k]]
            n += 1
    return n


@numba.njit(inline="always", cache=True, nogil=True)
def _clear_marks(hole, lo, hi, hp, wp):
    """Zero ``hole`` over the row spans (first and last usable column ``lo``, ``hi`` of each row)."""
    for i in range(1, hp - 1):  # usable pixels lie inside the row spans
        for p in range(np.uint64(i * wp + max(lo[i], 0)), np.uint64(max(i * wp + min(hi[i], wp - 1) + 1, 0))):
            hole[p] = 0  # (unsigned: no negative-index checks, a plain store loop)


@numba.njit(inline="always", cache=True, nogil=True)
def _flag_seeds(seed, cf, qf, nf, hole, row0, ja, jb, first_open):
    """Branch-free over columns ja .. jb - 1 of the row that starts at pixel row0: flag in ``seed`` the
    reliable pixels off the cuts outside every component or in one that may be open (>= first_open),
    in no hole found before (in rows above). Only these can start a hole; the others (nearly all of a
    face) are passed over a word (eight pixels) at a time."""
    for x in range(np.uint64(ja), np.uint64(jb)):  # unsigned: no negative-index checks
        q = np.uint64(row0) + x
        c = cf[q]
        seed[x] = np.uint8(1) if (((c <= 0) | (c >= first_open)) & (qf[q] != 255) & (nf[q] == 0)
                                  & (hole[q] == 0)) else np.uint8(0)


@numba.njit(cache=True, nogil=True)
def _fill_holes(px, cm, lo, hi, scratch, rules):
    """Order the usable pixels left out inside one anchored component, piece by piece (see
    :func:`fill_holes`): ``px`` :class:`_Pixels`, ``cm`` :class:`_Components` (written), ``lo`` /
    ``hi`` the first and last usable column of each padded row, ``scratch`` the (hole, stack, members)
    work arrays of :class:`_Work`, ``rules`` :class:`_Rules`. Returns the number of pixels filled.

    The search of a hole notes, per member, the members beside it; the pieces' search notes the
    anchored pixels beside each member, so that the links need not look at the full-image arrays again
    but for the phase and the orders. A hole of one piece (most of them) is decided directly: what the
    general decision comes to for it."""
    hp = px.height
    wp = px.width
    hole, stack, members = scratch
    _clear_marks(hole, lo, hi, hp, wp)
    work = _work(hole, stack, members)
    mem, pieces, links, csr = work.members, work.pieces, work.links, work.csr
    cf, kind = cm.comp, cm.kind
    qf, nf = px.qbin, px.near
    cap = members.size
    n_blobs = 0
    n_filled = 0
    g = 0  # hole marks: members of a hole get consecutive numbers from its ``base``
    first_open = kind.size  # the first open component (components >= it may be open)
    for c in range(kind.size - 1, 0, -1):
        if kind[c] == _FILLABLE:
            first_open = c
    seed = np.zeros((wp + 7) // 8 * 8, np.uint8)  # per column of a row: a hole may start there
    words = seed.view(np.uint64)
    u3 = np.uint64(3)
    for i0 in range(1, hp - 1):
        row0 = i0 * wp
        ja = max(lo[i0], 1)
        jb = min(hi[i0], wp - 2) + 1
        if ja >= jb:
            continue  # (no usable pixel)
        _flag_seeds(seed, cf, qf, nf, hole, row0, ja, jb, first_open)
        # the seeds in order: the set bytes of each word, lowest first
        _clear_word_ends(seed, ja, jb)
        for wi in range(ja >> 3, (jb + 7) >> 3):
            w = words[wi]
            while w != 0:
                b = trailing_zeros(w) >> u3
                w &= ~(np.uint64(255) << (b << u3))
                p0 = row0 + wi * 8 + np.int64(b)
                if kind[cf[p0]] != _FILLABLE or hole[p0] != 0:  # (hole: in a hole found before)
                    continue
                g, base, size, target, ok, between = _search_hole(p0, g, px, cm, work, rules.multi)
                if not ok or target == 0 or size > rules.max_hole or size > cap:
                    continue
                n_pieces, n_blobs = _find_pieces(base, size, target, n_blobs, px, cm, work, rules)
                n_links = _link_pieces(size, target, px, cm, work, rules)
                _refuse_ways_out(n_pieces, between, pieces, rules)
                if n_pieces == 1:
                    _decide_one(n_links, links, pieces, rules.min_links)
                else:
                    _decide_pieces(n_pieces, n_links, links, pieces, csr, rules.min_links, rules.strong_links)
                n_filled += _commit(size, target, cm, mem, pieces)
    return n_filled


@numba.njit(cache=True, nogil=True)
def _kinds(anchored, sizes, max_open):
    """(n_components + 1,) uint8 kind of each component in fill_holes: _ANCHORED, _FILLABLE (at most
    ``max_open`` pixels, and index 0: no component) or _BLOCKING."""
    kind = np.empty(anchored.size, np.uint8)
    for c in range(anchored.size):
        kind[c] = _ANCHORED if anchored[c] else (_FILLABLE if sizes[c] <= max_open else _BLOCKING)
    kind[0] = _FILLABLE
    return kind
