"""Stage 3 of the unwrapping: the quality-guided, depth-limited growth of the core regions into the
pixels left out, and the drop of the grown pixels where two components touch.
"""

from __future__ import annotations

import numba
import numpy as np

from rig.decode.unwrap._codes import _INVALID, _UNREL, N_BINS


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
    Returns (n_rejected, n_contacts)."""
    hp, wp = qbin_pad.shape
    qbin = qbin_pad.ravel()
    kr = kr_pad.ravel()
    kd = kd_pad.ravel()
    lab = lab_pad.ravel()
    order = ord_pad.ravel()
    nb = N_BINS
    head = np.full(256, -1, np.int32)  # every uint8 bucket: the unusable one (255) is written, never used
    cur = nb
    cap = c_p.size
    m = 0
    unrel = np.int8(_UNREL)
    # unsigned pixel indices: numba then needs no negative-index checks
    u1 = np.uint64(1)
    uwp = np.uint64(wp)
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
        # the unwrapped neighbours across reliable edges: right, left, below, above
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
        d0 = min(min(da, db), min(dc, dd))
        r0 = ra if va else (rb if vb else (rc if vc else (rd if vd else -1)))
        o0 = oa if va else (ob if vb else (oc if vc else od))
        differ = ((va & ((ra != r0) | (oa != o0))) | (vb & ((rb != r0) | (ob != o0)))
                  | (vc & ((rc != r0) | (oc != o0))) | (vd & ((rd != r0) | (od != o0))))
        if differ or r0 < 0:  # rejected; two regions meet through p where their roots differ
            n_rej += 1
            lab[p] = -1
            q0 = qa if va else (qb if vb else (qc if vc else qd))
            for t in range(4):
                if t == 0:
                    v, rq, q = va, ra, qa
                elif t == 1:
                    v, rq, q = vb, rb, qb
                elif t == 2:
                    v, rq, q = vc, rc, qc
                else:
                    v, rq, q = vd, rd, qd
                if v and rq != r0 and m < cap:
                    c_p[m] = np.int32(q0)
                    c_q[m] = np.int32(q)
                    m += 1
            continue
        if d0 > max_depth:
            continue  # too far from the core for now; a closer neighbour may queue it again
        lab[p] = grown_label + r0
        order[p] = o0
        depth[p] = d0
        root_size[r0] += 1
        for t in range(4):
            if t == 0:
                q = qa
                k = ka
            elif t == 1:
                q = qb
                k = kb
            elif t == 2:
                q = qc
                k = kc
            else:
                q = qd
                k = kk
            lq = lab[q]
            rq = root_of[np.uint64(max(lq, 0))]
            if min(lq, abs(rq - r0)) > 0 and m < cap:  # lq > 0 and rq != r0 in one test (rare)
                c_p[m] = np.int32(p)
                c_q[m] = np.int32(q)
                m += 1
            b = np.uint64(qbin[q])
            qq = queued[q]
            push = (lq == 0) & (k != unrel) & (qq == 0) & (b != _INVALID)
            hb = head[b]
            nq = nxt[q]
            nxt[q] = hb if push else nq
            head[b] = np.int32(q) if push else hb
            queued[q] = qq | np.uint8(push)
            cb = min(np.uint64(cur), b)
            cur = np.int64(cb) if push else cur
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
