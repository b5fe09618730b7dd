"""Stage 3 of the unwrapping: the quality-guided, depth-limited growth of the core regions into the
pixels left out, and the drop of the grown pixels where two components touch.
"""

from __future__ import annotations

import numba
import numpy as np

from rig.decode.unwrap._codes import _INVALID, _UNREL, N_BINS


@numba.njit(inline="always", cache=True)
def _seed_queue(qbin, kr, kd, lab, rest, n_rest, wp, head, nxt, queued):
    """Queue the left-out pixels ``rest`` next to a core pixel across a reliable edge, each in the
    bucket of its reliability (``head`` / ``nxt``: the buckets' linked lists; ``queued``: 1 for
    the queued pixels, 0 for the others). Returns the lowest bucket queued (N_BINS: none)."""
    unrel = np.int8(_UNREL)
    u1 = np.uint64(1)
    uwp = np.uint64(wp)
    cur = N_BINS
    for t in range(n_rest):
        p = np.uint64(rest[t])
        adjacent = (((kr[p] != unrel) & (lab[p + u1] > 0)) | ((kr[p - u1] != unrel) & (lab[p - u1] > 0))
                    | ((kd[p] != unrel) & (lab[p + uwp] > 0)) | ((kd[p - uwp] != unrel) & (lab[p - uwp] > 0)))
        b = qbin[p]
        hb = head[b]
        nxt[p] = hb  # p is in no queue yet
        head[b] = np.int32(p) if adjacent else hb
        queued[p] = np.uint8(adjacent)
        cur = min(cur, np.int64(b)) if adjacent else cur
    return cur


@numba.njit(inline="always", cache=True)
def _neighbours(p, wp, kr, kd, lab, order, depth, root_of, off_of, grown_label, far):
    """Pixel p's four neighbours, right, left, below and above, as seen from p: their pixels q, the
    order steps k of the edges to them, whether each is unwrapped across a reliable edge (v), its
    root (r), the order it gives p in the root's frame (o) and p's depth through it (d: 1 from a
    core pixel, one more than a grown one's, ``far`` without v). Each a tuple of four."""
    unrel = np.int8(_UNREL)
    u1 = np.uint64(1)
    uwp = np.uint64(wp)
    qa = p + u1
    qb = p - u1
    qc = p + uwp
    qd = p - uwp
    ka = kr[p]
    kb = kr[qb]
    kc = kd[p]
    kk = kd[qd]
    la = lab[qa]
    lb = lab[qb]
    lc = lab[qc]
    ld = lab[qd]
    va = (ka != unrel) & (la > 0)
    vb = (kb != unrel) & (lb > 0)
    vc = (kc != unrel) & (lc > 0)
    vd = (kk != unrel) & (ld > 0)
    ia = np.uint64(max(la, 0))
    ib = np.uint64(max(lb, 0))
    ic = np.uint64(max(lc, 0))
    id_ = np.uint64(max(ld, 0))
    ra = root_of[ia]
    rb = root_of[ib]
    rc = root_of[ic]
    rd = root_of[id_]
    oa = order[qa] + off_of[ia] - ka
    ob = order[qb] + off_of[ib] + kb
    oc = order[qc] + off_of[ic] - kc
    od = order[qd] + off_of[id_] + kk
    da = np.int64(depth[qa]) + 1  # loads outside the selects (they stay branch-free then)
    db = np.int64(depth[qb]) + 1
    dc = np.int64(depth[qc]) + 1
    dd = np.int64(depth[qd]) + 1
    da = da if la >= grown_label else 1  # core pixels: depth 0
    db = db if lb >= grown_label else 1
    dc = dc if lc >= grown_label else 1
    dd = dd if ld >= grown_label else 1
    da = da if va else far
    db = db if vb else far
    dc = dc if vc else far
    dd = dd if vd else far
    return (qa, qb, qc, qd), (ka, kb, kc, kk), (va, vb, vc, vd), (ra, rb, rc, rd), (oa, ob, oc, od), (da, db, dc, dd)


@numba.njit(inline="always", cache=True)
def _agreement(v, r, o):
    """The root and order the first unwrapped neighbour gives (root -1: none), and whether another
    one gives a different root or order."""
    va, vb, vc, vd = v
    ra, rb, rc, rd = r
    oa, ob, oc, od = o
    r0 = ra if va else (rb if vb else (rc if vc else (rd if vd else -1)))
    o0 = oa if va else (ob if vb else (oc if vc else od))
    differ = ((va & ((ra != r0) | (oa != o0))) | (vb & ((rb != r0) | (ob != o0)))
              | (vc & ((rc != r0) | (oc != o0))) | (vd & ((rd != r0) | (od != o0))))
    return r0, o0, differ


@numba.njit(inline="always", cache=True)
def _contacts_of_rejected(q, v, r, r0, c_p, c_q, m):
    """A rejected pixel: where two regions meet through it, the contacts between its first
    unwrapped neighbour and each one of another root, from ``m`` on in (c_p, c_q) (as many as
    they hold). Returns the new number of contacts."""
    qa, qb, qc, qd = q
    va, vb, vc, vd = v
    ra, rb, rc, rd = r
    cap = c_p.size
    q0 = qa if va else (qb if vb else (qc if vc else qd))
    for t in range(4):
        if t == 0:
            vt, rq, qt = va, ra, qa
        elif t == 1:
            vt, rq, qt = vb, rb, qb
        elif t == 2:
            vt, rq, qt = vc, rc, qc
        else:
            vt, rq, qt = vd, rd, qd
        if vt and rq != r0 and m < cap:
            c_p[m] = np.int32(q0)
            c_q[m] = np.int32(qt)
            m += 1
    return m


@numba.njit(inline="always", cache=True)
def _queue_neighbours(p, q, k, r0, cur, m, lab, root_of, qbin, queued, nxt, head, c_p, c_q):
    """A pixel p just grown from root r0: its neighbours across reliable edges that are not
    unwrapped and not queued go into the queue of their bucket; those of another root are
    contacts (from ``m`` on in c_p, c_q). Returns (the lowest bucket queued, the number of contacts)."""
    qa, qb, qc, qd = q
    ka, kb, kc, kk = k
    unrel = np.int8(_UNREL)
    cap = c_p.size
    for t in range(4):
        if t == 0:
            qt = qa
            kt = ka
        elif t == 1:
            qt = qb
            kt = kb
        elif t == 2:
            qt = qc
            kt = kc
        else:
            qt = qd
            kt = kk
        lq = lab[qt]
        rq = root_of[np.uint64(max(lq, 0))]
        if min(lq, abs(rq - r0)) > 0 and m < cap:  # lq > 0 and rq != r0 in one test (rare)
            c_p[m] = np.int32(p)
            c_q[m] = np.int32(qt)
            m += 1
        b = np.uint64(qbin[qt])
        qq = queued[qt]
        push = (lq == 0) & (kt != unrel) & (qq == 0) & (b != _INVALID)
        hb = head[b]
        nq = nxt[qt]
        nxt[qt] = hb if push else nq
        head[b] = np.int32(qt) if push else hb
        queued[qt] = qq | np.uint8(push)
        cb = min(np.uint64(cur), b)
        cur = np.int64(cb) if push else cur
    return cur, m


@numba.njit(cache=True, nogil=True)
def _grow(qbin_pad, kr_pad, kd_pad, lab_pad, ord_pad, root_of, off_of, root_size, max_depth, rest, n_rest,
          grown_label, c_p, c_q, depth, queued, nxt):
    """Quality-guided, depth-limited growth of the core regions into the left-out pixels.

    Grown pixels get the label ``grown_label + root`` (their root's, told apart from the core
    pixels: ``root_of`` / ``off_of`` map it to the root and 0) and the order in the root's frame
    (lab = -1 marks a rejected pixel). Contacts between different roots are recorded as pixel pairs
    (c_p, c_q). depth / queued / nxt need no clearing: they are read only where written (the
    left-out pixels' queued flags first of all). The common cases run without branches (the
    outcomes are unpredictable); the rare ones (disagreeing neighbours, contacts) take a branch.
    Unsigned pixel indices: numba then needs no negative-index checks.
    Returns (n_rejected, n_contacts)."""
    hp, wp = qbin_pad.shape
    qbin = qbin_pad.ravel()
    kr = kr_pad.ravel()
    kd = kd_pad.ravel()
    lab = lab_pad.ravel()
    order = ord_pad.ravel()
    nb = N_BINS
    head = np.full(256, -1, np.int32)  # every uint8 bucket: the unusable one (255) is written, never used
    cur = _seed_queue(qbin, kr, kd, lab, rest, n_rest, wp, head, nxt, queued)
    m = 0
    n_rej = 0
    far = max_depth + 1
    while True:
        while cur < nb and head[cur] == -1:
            cur += 1
        if cur >= nb:
            break
        p = np.uint64(head[cur])
        head[cur] = nxt[p]
        queued[p] = 0
        q, k, v, r, o, d = _neighbours(p, wp, kr, kd, lab, order, depth, root_of, off_of, grown_label, far)
        d0 = min(min(d[0], d[1]), min(d[2], d[3]))
        r0, o0, differ = _agreement(v, r, o)
        if differ or r0 < 0:  # rejected; two regions meet through p where their roots differ
            n_rej += 1
            lab[p] = -1
            m = _contacts_of_rejected(q, v, r, r0, c_p, c_q, m)
            continue
        if d0 > max_depth:
            continue  # too far from the core for now; a closer neighbour may queue it again
        lab[p] = grown_label + r0
        order[p] = o0
        depth[p] = d0
        root_size[r0] += 1
        cur, m = _queue_neighbours(p, q, k, r0, cur, m, lab, root_of, qbin, queued, nxt, head, c_p, c_q)
    return n_rej, m


@numba.njit(cache=True, nogil=True)
def _drop_at_contacts(lab_pad, n_labels, comp_of, c_p, c_q, n_contacts, radius, lo, hi):
    """Where two different final components touch: drop both contact pixels and the grown
    pixels (labels > ``n_labels``, see _grow) within ``radius`` (Manhattan) of them (in the row spans
    lo..hi: lab is not written far outside them). Returns the number of pixels dropped."""
    hp, wp = lab_pad.shape
    lab = lab_pad.ravel()
    dropped = 0
    for t in range(n_contacts):
        p = c_p[t]
        q = c_q[t]
        lp = lab[p]
        lq = lab[q]
        if lp <= 0 or lq <= 0:
            continue
        cp = comp_of[lp]
        cq = comp_of[lq]
        if cp == cq or cp == 0 or cq == 0:
            continue
        for c in (p, q):
            ci = c // wp
            cj = c - ci * wp
            for di in range(-radius, radius + 1):
                ii = ci + di
                if ii < 1 or ii >= hp - 1:
                    continue
                span = radius - abs(di)
                for dj in range(-span, span + 1):
                    jj = cj + dj
                    if jj < max(lo[ii], 1) or jj > min(hi[ii], wp - 2):
                        continue
                    x = ii * wp + jj
                    if lab[x] > 0 and (lab[x] > n_labels or x == p or x == q):
                        lab[x] = 0
                        dropped += 1
    return dropped
