"""The frame loop's per-pixel work as compiled loops (numba).

A frame's work is a chain of small steps (a class lookup, a blob, a seam's unmixing, a disk,
a centroid, an oriented mask, a vote). As numpy array operations that chain was some 250 calls
per frame, and their fixed cost alone (about 1 ms a frame here) was twice the frame loop's
whole budget at 640 x 480. As loops it is a few calls per frame: `coarse` (the class map and
its seed blobs), `candidates` and `fine_inputs` (what the blobs are, and what the fine stage
takes), `fine` (every window's colour fractions, the robots' poses and the ball) and `place`
(the mapped points' checks and the headings); the others are their parts.

Conventions: a window is n x n pixels, n = 2 half + 1, pixel (y, x) at offset (x - half,
y - half) from the window's centre (integer pixels). `fractions` lists, per window, only the
pixels that hold a marker or line colour, each a blend of class c1 (share alpha) and class c2
(share 1 - alpha). Centroids are NaN where their weight is 0.

The functions are compiled on first use and cached on disk beside this file (or in
NUMBA_CACHE_DIR); `warm_up` does it at start-up, so that no frame is the one that waits.
"""

from __future__ import annotations

import logging
import math
import time

import numpy as np
from numba import njit

log = logging.getLogger(__name__)

# numpy error model: a division by zero gives inf or NaN (handled) instead of raising
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def _root(parent, a):
    while parent[a] != a:
        parent[a] = parent[parent[a]]  # path halving
        a = parent[a]
    return a


@njit(**_JIT)
def coarse(code, lut, seed_bit):
    """The class of each pixel of a coarse image (code: its BGR565 codes, lut: class by code)
    and the 8-connected blobs of each seed class (the classes with `seed_bit` set), labelled
    in the same pass (union-find over two rows of labels).

    Returns the class map (h, w) and, per blob, its class (with seed_bit), pixel count and
    mean column and row."""
    h, w = code.shape
    n_words = (h * w + 7) // 8
    buf = np.empty(n_words * 8, np.uint8)
    buf[h * w:] = 0
    cls = buf[:h * w].reshape(h, w)
    words = buf.view(np.uint64)
    cap = h * w // 2 + 2
    # (set when a label is made: zeroing arrays this size would cost more than the pass)
    parent = np.empty(cap, np.int64)
    count = np.empty(cap)
    su = np.empty(cap)
    sv = np.empty(cap)
    kind = np.empty(cap, np.uint8)
    labels = np.empty((2, w), np.int64)  # this row's and the row above's
    for i in range(h):
        for j in range(w):
            cls[i, j] = lut[code[i, j]]  # (a loop of its own: the compiler vectorises it)
    # Seeds are a few hundred pixels of tens of thousands: eight classes are tested at once.
    mask = np.uint64(seed_bit) * np.uint64(0x0101010101010101)
    n = 1
    for q in range(n_words):
        if not words[q] & mask:
            continue
        for p in range(q * 8, min(q * 8 + 8, h * w)):
            i, j = p // w, p % w
            row, above = i & 1, 1 - (i & 1)
            c = cls[i, j]
            if not c & seed_bit:
                continue  # (its label is never read: neighbours are matched by class first)
            lab = 0
            # the neighbours already visited: left, and the three above
            if j > 0 and cls[i, j - 1] == c:
                lab = labels[row, j - 1]
            if i > 0:
                for jj in range(max(j - 1, 0), min(j + 2, w)):
                    if cls[i - 1, jj] == c:
                        other = labels[above, jj]
                        if lab == 0:
                            lab = other
                        elif other != lab:
                            ra, rb = _root(parent, lab), _root(parent, other)
                            if ra != rb:
                                parent[max(ra, rb)] = min(ra, rb)
            if lab == 0:
                lab = n
                parent[n] = n
                kind[n] = c
                count[n] = su[n] = sv[n] = 0.0
                n += 1
            count[lab] += 1.0
            su[lab] += j
            sv[lab] += i
            labels[row, j] = lab
    # Each label's sums into its root's.
    roots = 0
    for a in range(n - 1, 0, -1):
        r = _root(parent, a)
        if r != a:
            count[r] += count[a]
            su[r] += su[a]
            sv[r] += sv[a]
        else:
            roots += 1
    out_kind = np.empty(roots, np.uint8)
    out = np.empty((roots, 3))
    k = 0
    for a in range(1, n):
        if parent[a] == a:
            out_kind[k] = kind[a]
            out[k, 0] = count[a]
            out[k, 1] = su[a] / count[a]
            out[k, 2] = sv[a] / count[a]
            k += 1
    return cls, out_kind, out


@njit(**_JIT)
def fractions(src, corners, n, lut, seed_bit, nominal, bg, ball_id, line_id):
    """The colour fractions of n x n windows of a BGR image, as a list of the pixels that
    hold a marker colour or the lines' (the rest, carpet and body, add nothing downstream).

    src the image, corners (W, 2) each window's top-left pixel (u, v); pixels beyond the
    image are the carpet. lut the class of each BGR565 code (`ColorTable.lut`, seed_bit
    cleared here), nominal (K, 3) the configured colour of each class, bg the carpet's class,
    ball_id the last marker class (classes 1..ball_id are the marker colours), line_id the
    lines' class.

    Returns start (W + 1,): window w's pixels are entries start[w] .. start[w + 1] - 1 of du,
    dv (offsets from the window's centre), c1, c2 (classes) and alpha (the share of c1; c2
    has the rest, and c1 == c2 off edges).

    Each pixel is a blend of two classes, found by projecting its colour onto the line between
    the two classes' colours as measured on the window's pure pixels (a per-robot colour
    model: lighting and compression shift colours away from the configured ones). Only pixels
    next to a different class, with a marker colour among them, are unmixed; the rest are
    pure."""
    h, w_img = src.shape[0], src.shape[1]
    nw = corners.shape[0]
    k = nominal.shape[0]
    p_n = n * n
    start = np.zeros(nw + 1, np.int64)
    du, dv = np.empty(nw * p_n, np.int32), np.empty(nw * p_n, np.int32)
    c1, c2 = np.empty(nw * p_n, np.uint8), np.empty(nw * p_n, np.uint8)
    alpha = np.empty(nw * p_n, np.float32)
    n_out = 0
    # Only the window's inscribed disk is read (the callers size windows so that what they
    # look for lies within it): the corners are carpet. Row y's pixels x0[y] .. x1[y] - 1.
    half = n // 2
    x0 = np.empty(n, np.int64)
    x1 = np.empty(n, np.int64)
    for y in range(n):
        span = int(math.sqrt(max((half + 0.5) ** 2 - (y - half) ** 2, 0.0)))
        x0[y], x1[y] = half - span, half + span + 1
    col = np.empty((n, n, 3), np.uint8)
    img = np.empty((n + 2, n + 2), np.uint8)  # the classes, with a border of one pixel
    pure = np.empty((n, n), np.bool_)
    near = np.empty((n, n), np.bool_)  # a marker pixel or next to one
    mu = np.empty((k, 3))
    count = np.empty(k)
    nb = np.empty(4, np.int64)
    seen = np.empty(3, np.int64)  # the pairs fitted for this pixel
    carpet = np.empty(3, np.uint8)
    for ch in range(3):
        carpet[ch] = np.uint8(nominal[bg, ch])
    clear = np.uint8(255 - seed_bit)
    marker = np.zeros(256, np.bool_)
    marker[1:ball_id + 1] = True
    listed = marker.copy()
    listed[line_id] = True
    for w in range(nw):
        u0, v0 = corners[w, 0], corners[w, 1]
        for y in range(n):
            for x in range(n):
                if x < x0[y] or x >= x1[y]:
                    img[y + 1, x + 1] = bg
                    continue
                yy, xx = v0 + y, u0 + x
                if 0 <= yy < h and 0 <= xx < w_img:
                    b, g, r = src[yy, xx, 0], src[yy, xx, 1], src[yy, xx, 2]
                else:  # a clipped copy of the edge would read as more of what touches it
                    b, g, r = carpet[0], carpet[1], carpet[2]
                col[y, x, 0], col[y, x, 1], col[y, x, 2] = b, g, r
                v = lut[((np.int64(r) >> 3) << 11) | ((np.int64(g) >> 2) << 5)
                        | (np.int64(b) >> 3)] & clear  # the BGR565 code
                # Unclassified pixels are blends at a marker's edge: their other end is the
                # window's background (the carpet), so they are counted as it.
                img[y + 1, x + 1] = bg if v == 0 else v
        # The border replicates the edge: a neighbour beyond the window is the pixel itself.
        for x in range(1, n + 1):
            img[0, x], img[n + 1, x] = img[1, x], img[n, x]
        for y in range(n + 2):
            img[y, 0], img[y, n + 1] = img[y, 1], img[y, n]
        mu[:] = 0.0
        count[:] = 0.0
        for y in range(n):
            for x in range(x0[y], x1[y]):
                v = img[y + 1, x + 1]
                up, down, left, right = img[y, x + 1], img[y + 2, x + 1], img[y + 1, x], img[
                    y + 1, x + 2]
                is_pure = (up == v) & (down == v) & (left == v) & (right == v)
                pure[y, x] = is_pure
                near[y, x] = (marker[v] | marker[up] | marker[down] | marker[left]
                              | marker[right])
                # Class means from every pure marker pixel and every fifth pure pixel of the
                # rest (the background's mean hardly changes, and it is most of the window).
                if is_pure and (marker[v] or (w * p_n + y * n + x) % 5 == 0):
                    count[v] += 1.0
                    for ch in range(3):
                        mu[v, ch] += col[y, x, ch]
        for c in range(k):
            for ch in range(3):
                mu[c, ch] = mu[c, ch] / count[c] if count[c] > 0 else nominal[c, ch]
        for y in range(n):
            for x in range(x0[y], x1[y]):
                own = img[y + 1, x + 1]
                best_a, best_1, best_2 = 1.0, own, own
                # Only blends with a marker colour matter (the carpet's speckle never does).
                if not (pure[y, x] or not near[y, x]):
                    best_a, best_1, best_2 = _unmix_pixel(col, img, mu, y, x, nb, seen)
                if listed[best_1] or listed[best_2]:
                    du[n_out], dv[n_out] = x - half, y - half
                    c1[n_out], c2[n_out], alpha[n_out] = best_1, best_2, best_a
                    n_out += 1
        start[w + 1] = n_out
    return start, du, dv, c1, c2, alpha


@njit(inline="always", **_JIT)  # (a call per edge pixel, with its arrays, costs more)
def _unmix_pixel(col, img, mu, y, x, nb, seen):
    """The blend (alpha, c1, c2) of window pixel (y, x) (in `img`, padded by one) that
    explains its colour best; see `fractions`."""
    own = img[y + 1, x + 1]
    nb[0], nb[1] = img[y, x + 1], img[y + 2, x + 1]  # up, down
    nb[2], nb[3] = img[y + 1, x], img[y + 1, x + 2]  # left, right
    lo, hi = 255, -1
    for q in range(4):
        if nb[q] != own:
            lo, hi = min(lo, nb[q]), max(hi, nb[q])
    # The candidate pairs: the pixel's class with its smallest and its largest
    # differing neighbour class, and the classes on either side of it (a
    # yellow-cyan seam can read as a third colour, light green). The pair whose
    # line between the two classes' colours passes closest to the pixel's colour
    # wins; its position along the line is the share.
    best, best_a, best_1, best_2 = np.inf, 1.0, own, own
    seen[:] = -1
    for q in range(4):
        if q == 0:
            fa, fb = own, lo
        elif q == 1:
            fa, fb = own, hi
        elif q == 2:
            fa, fb = nb[0], nb[1]
        else:
            fa, fb = nb[2], nb[3]
        if fa == fb:
            continue
        # A pair already fitted (in either order: the same line) is not fitted
        # again; at a straight edge all four are the same pair.
        key = min(fa, fb) * 256 + max(fa, fb)
        if key == seen[0] or key == seen[1] or key == seen[2]:
            continue
        seen[min(q, 2)] = key
        dd, od, oo = 0.0, 0.0, 0.0
        for ch in range(3):
            off = col[y, x, ch] - mu[fa, ch]
            d = mu[fa, ch] - mu[fb, ch]
            dd += d * d
            od += off * d
            oo += off * off
        dd = max(dd, 1e-3)
        # colour = mb + t (ma - mb)  <=>  colour - ma = (t - 1) d
        tm1 = min(max(od / dd, -1.0), 0.0)
        res = oo - (2 * od - tm1 * dd) * tm1
        if res < best:
            best, best_a, best_1, best_2 = res, tm1 + 1.0, fa, fb
    return best_a, best_1, best_2


@njit(inline="always", **_JIT)
def _share(alpha, c1, c2, k):
    """The share of a pixel blended from c1 (share alpha) and c2 (the rest) that is k."""
    return (alpha if c1 == k else 0.0) + (1.0 - alpha if c2 == k else 0.0)


@njit(**_JIT)
def _disk_centroid(du, dv, wt, cnt, cu, cv, qu, qv, radius):
    """Weight and centroid of the first cnt listed pixels' wt (offsets du, dv from the window
    centre (cu, cv)) within radius of (qu, qv), all in absolute pixels."""
    m, su, sv = 0.0, 0.0, 0.0
    r2 = radius * radius
    eu0, ev0 = cu - qu, cv - qv
    for q in range(cnt):
        eu, ev = eu0 + du[q], ev0 + dv[q]
        if eu * eu + ev * ev < r2:
            m += wt[q]
            su += wt[q] * du[q]
            sv += wt[q] * dv[q]
    if m > 0:
        return m, cu + su / m, cv + sv / m
    return m, np.nan, np.nan


@njit(**_JIT)
def poses(start, pdu, pdv, c1, c2, alpha, centre, seeds, team_cls, s, mj, id_index, geo):
    """Each robot's pose from its window (windows 0 .. R - 1 of `fractions`' list, start ..
    alpha, centred at centre); see `Detector.detect` for the steps.

    seeds (R, 2) the team patches' coarse centres, team_cls (R,) their classes, s (R,) pixels
    per cm, mj (R, 2, 2) field cm per pixel (columns u and v), id_index (256,) each class's
    index among the ID colours (-1 for the others), geo the layout: lever, half side, the
    team patch's centre along the robot, its rectangle (a0, a1, b0, b1), the front squares'
    extent along the robot (fa0, fa1), and how far across the masks reach in pixels.

    Returns t (R, 2) the team patch's centroid, f (R, 2) the front point, the team and ID
    patches' areas (pixels), votes_l and votes_r (R, n_ids) each ID colour's weight in the
    left and right square, and the lever measured in cm."""
    lever_cm, half_cm, a_team, a0, a1, b0, b1, fa0, fa1, grow_px = (
        geo[0], geo[1], geo[2], geo[3], geo[4], geo[5], geo[6], geo[7], geo[8], geo[9])
    r_n = seeds.shape[0]
    p_n = 1
    for i in range(r_n):
        p_n = max(p_n, start[i + 1] - start[i])
    n_ids = 0
    for c in range(256):
        n_ids = max(n_ids, id_index[c] + 1)
    t_out = np.full((r_n, 2), np.nan)
    f_out = np.full((r_n, 2), np.nan)
    team_area = np.zeros(r_n)
    id_area = np.zeros(r_n)
    votes_l = np.zeros((r_n, n_ids))
    votes_r = np.zeros((r_n, n_ids))
    lever = np.full(r_n, np.nan)
    # Per robot, the list of its window's pixels that carry team or ID colour (the rest add
    # nothing to any sum below): offsets, the team and the ID colours' weights, the ID
    # colours' indices and the share of the first.
    du, dv = np.empty(p_n), np.empty(p_n)
    tw, iw, share = np.empty(p_n), np.empty(p_n), np.empty(p_n)
    j1s, j2s = np.empty(p_n, np.int64), np.empty(p_n, np.int64)
    bb = np.empty(p_n)
    front = np.empty(p_n, np.bool_)
    for i in range(r_n):
        cu, cv, si = centre[i, 0], centre[i, 1], s[i]
        m00, m01, m10, m11 = mj[i, 0, 0], mj[i, 0, 1], mj[i, 1, 0], mj[i, 1, 1]
        tc = team_cls[i]
        cnt = 0
        for e in range(start[i], start[i + 1]):
            a_, k1, k2 = alpha[e], c1[e], c2[e]
            j1, j2 = id_index[k1], id_index[k2]
            t_w = _share(a_, k1, k2, tc)
            i_w = (a_ if j1 >= 0 else 0.0) + (1.0 - a_ if j2 >= 0 else 0.0)
            if t_w > 0 or i_w > 0:
                du[cnt], dv[cnt] = pdu[e], pdv[e]
                tw[cnt], iw[cnt], share[cnt], j1s[cnt], j2s[cnt] = t_w, i_w, a_, j1, j2
                cnt += 1
        # 0: the team patch's core around the seed, then the ID colour around that, pulled
        # towards its densest part (mean shift): a touching neighbour's ID squares are in the
        # first ring too, but they lose the second.
        _, tu, tv = _disk_centroid(du, dv, tw, cnt, cu, cv, seeds[i, 0], seeds[i, 1], 2.2 * si)
        _, fu, fv = _disk_centroid(du, dv, iw, cnt, cu, cv, tu, tv,
                                   (lever_cm + half_cm * 0.9) * si)
        m, gu, gv = _disk_centroid(du, dv, iw, cnt, cu, cv, fu, fv,
                                   0.8 * half_cm * math.sqrt(2) * si)
        if m > 0:
            fu, fv = gu, gv
        # 1, 2: oriented masks of the patches in the current pose (they keep touching robots
        # apart); the second pass starts from the first's pose. The masks reach most of a
        # pixel beyond the patch edges, for the partial pixels. (Ending them at the edges
        # across the robot, where a touching neighbour's patch lies, was tried: it costs
        # isolated robots more than it gives touching ones.)
        grow, grow_b = 0.8 / si, grow_px / si  # a pixel's reach, in cm
        ta_mid, ta_half = (a0 + a1) / 2, (a1 - a0) / 2 + grow
        fa_mid, fa_half = (fa0 + fa1) / 2, (fa1 - fa0) / 2 + grow
        b_mid, b_half = (b0 + b1) / 2, (b1 - b0) / 2 + grow_b
        # a along the robot and b across it, in field cm from the marker's centre, are dot
        # products of the pixel offset with M^T A and M^T B, where M is the local cm per pixel
        # map, A the robot's axis in cm and B = +-A turned a quarter: the sign of det M keeps
        # b > 0 on the image's left of the axis, where the votes expect it.
        sign = 1.0 if m00 * m11 - m01 * m10 >= 0 else -1.0
        ta = ia = 0.0
        for _ in range(2):
            axu, axv = fu - tu, fv - tv
            xu, xv = tu - axu * (a_team / lever_cm), tv - axv * (a_team / lever_cm)
            au, av = m00 * axu + m01 * axv, m10 * axu + m11 * axv
            nrm = max(math.hypot(au, av), 1e-9)
            au, av = au / nrm, av / nrm
            bu, bv = av * sign, -au * sign
            dau, dav = au * m00 + av * m10, au * m01 + av * m11
            dbu, dbv = bu * m00 + bv * m10, bu * m01 + bv * m11
            a_off = dau * (xu - cu) + dav * (xv - cv)
            b_off = dbu * (xu - cu) + dbv * (xv - cv)
            ta = tsu = tsv = ia = isu = isv = 0.0
            for q in range(cnt):
                b = dbu * du[q] + dbv * dv[q] - b_off
                bb[q] = b
                front[q] = False
                if abs(b - b_mid) > b_half:
                    continue
                a = dau * du[q] + dav * dv[q] - a_off
                if abs(a - ta_mid) <= ta_half:
                    ta += tw[q]
                    tsu += tw[q] * du[q]
                    tsv += tw[q] * dv[q]
                if abs(a - fa_mid) <= fa_half:
                    front[q] = True
                    ia += iw[q]
                    isu += iw[q] * du[q]
                    isv += iw[q] * dv[q]
            tu, tv = (cu + tsu / ta, cv + tsv / ta) if ta > 0 else (np.nan, np.nan)
            fu, fv = (cu + isu / ia, cv + isv / ia) if ia > 0 else (np.nan, np.nan)
        team_area[i], id_area[i] = ta, ia
        # Votes: each ID colour's weight inside the left and the right square.
        for q in range(cnt):
            if front[q]:
                votes = votes_l if bb[q] > 0 else votes_r
                if j1s[q] >= 0:
                    votes[i, j1s[q]] += share[q]
                if j2s[q] >= 0:
                    votes[i, j2s[q]] += 1.0 - share[q]
        kl, kr = np.argmax(votes_l[i]), np.argmax(votes_r[i])
        # Where the two squares differ in colour, the front point is the midpoint of each
        # colour's own centroid, not their joint centroid: a colour that compression or
        # lighting thins (magenta beside cyan) would pull the joint one sideways. Each colour
        # is taken in its own square and most of a pixel beyond the seam (a yellow-cyan seam
        # that blurs into light green is then not counted as the other one).
        ml = lsu = lsv = mr = rsu = rsv = 0.0
        for q in range(cnt):
            if not front[q]:
                continue
            a_, j1, j2 = share[q], j1s[q], j2s[q]
            if bb[q] > -grow_b:
                wl = _share(a_, j1, j2, kl)
                ml += wl
                lsu += wl * du[q]
                lsv += wl * dv[q]
            if bb[q] < grow_b:
                wr = _share(a_, j1, j2, kr)
                mr += wr
                rsu += wr * du[q]
                rsv += wr * dv[q]
        if kl != kr and ml > 0 and mr > 0:
            fu = cu + (lsu / ml + rsu / mr) / 2
            fv = cv + (lsv / ml + rsv / mr) / 2
        t_out[i, 0], t_out[i, 1], f_out[i, 0], f_out[i, 1] = tu, tv, fu, fv
        lu, lv = fu - tu, fv - tv
        lever[i] = math.hypot(m00 * lu + m01 * lv, m10 * lu + m11 * lv)
    return t_out, f_out, team_area, id_area, votes_l, votes_r, lever


@njit(**_JIT)
def ball_moments(start, pdu, pdv, c1, c2, alpha, first, centre, pts, r_px, ball_id, line_id):
    """For each ball candidate (window first + i of `fractions`' list, centred at centre[i]):
    (B, 6) sums of the orange within 1.5 radii of its coarse centre times [1, du, dv, du^2,
    dv^2, du dv] (offsets from the window's centre), and (B, 2) its centre (see
    `Detector.detect`)."""
    b_n = pts.shape[0]
    mo = np.zeros((b_n, 6))
    out = np.empty((b_n, 2))
    for i in range(b_n):
        cu, cv, r = centre[i, 0], centre[i, 1], r_px[i]
        e0, e1 = start[first + i], start[first + i + 1]
        r2 = (1.5 * r) ** 2
        for e in range(e0, e1):
            a_, k1, k2 = alpha[e], c1[e], c2[e]
            wp = _share(a_, k1, k2, ball_id)
            du, dv = pdu[e], pdv[e]
            eu, ev = cu + du - pts[i, 0], cv + dv - pts[i, 1]
            if wp > 0 and eu * eu + ev * ev < r2:
                mo[i, 0] += wp
                mo[i, 1] += wp * du
                mo[i, 2] += wp * dv
                mo[i, 3] += wp * du * du
                mo[i, 4] += wp * dv * dv
                mo[i, 5] += wp * du * dv
        if mo[i, 0] > 0:
            qu, qv = cu + mo[i, 1] / mo[i, 0], cv + mo[i, 2] / mo[i, 0]
        else:
            qu, qv = pts[i, 0], pts[i, 1]
        # The orange within the radius (and its edge pixel) and the white well inside it (a
        # highlight), taken twice: the second from a centre the highlight no longer pulls.
        ro2, rw2 = (r + 1.0) ** 2, (0.8 * r) ** 2
        for _ in range(2):
            m = su = sv = 0.0
            for e in range(e0, e1):
                a_, k1, k2 = alpha[e], c1[e], c2[e]
                ow = _share(a_, k1, k2, ball_id)
                ww = _share(a_, k1, k2, line_id)
                du, dv = pdu[e], pdv[e]
                eu, ev = cu + du - qu, cv + dv - qv
                e2 = eu * eu + ev * ev
                wp = (ow if e2 < ro2 else 0.0) + (ww if e2 < rw2 else 0.0)
                m += wp
                su += wp * du
                sv += wp * dv
            if m > 0:
                qu, qv = cu + su / m, cv + sv / m
        out[i, 0], out[i, 1] = qu, qv
    return mo, out


@njit(**_JIT)
def grid_lookup(grid, jac_grid, px, sx, sy):
    """(N,) values of grid and (N, 2, 2) of jac_grid at the cells nearest each point (px in
    pixels; sx, sy cells per pixel)."""
    n_pts = px.shape[0]
    s = np.empty(n_pts)
    jac = np.empty((n_pts, 2, 2))
    for i in range(n_pts):
        r = min(max(int(np.rint(px[i, 1] * sy)), 0), grid.shape[0] - 1)
        c = min(max(int(np.rint(px[i, 0] * sx)), 0), grid.shape[1] - 1)
        s[i] = grid[r, c]
        jac[i] = jac_grid[r, c]
    return s, jac


@njit(**_JIT)
def plan(kinds, blobs, s, ball_code, team_area_cm2, speck_fraction, ball_area_cm2, ball_lo,
         ball_hi):
    """What each coarse blob is: 0 nothing (a speck, or orange of the wrong size), -1 a ball
    candidate, n > 0 a team blob holding n patches (n > 1: touching robots, to be split).

    blobs (N, 3) pixel count, u, v in full pixels; s (N,) pixels per cm at each."""
    out = np.zeros(kinds.shape[0], np.int64)
    for i in range(kinds.shape[0]):
        area, s2 = blobs[i, 0], s[i] * s[i]
        if kinds[i] == ball_code:
            ratio = area / max(ball_area_cm2 * s2, 1e-9)
            if ball_lo < ratio < ball_hi:
                out[i] = -1
        else:
            ratio = area / max(team_area_cm2 * s2, 1e-9)
            if ratio >= speck_fraction:
                out[i] = int(np.rint(ratio)) if ratio > 1.6 else 1
    return out


@njit(**_JIT)
def candidates(kinds, blobs, step, grid, jac_grid, sx, sy, s_default, ball_code, consts):
    """The coarse blobs (in coarse pixels: scaled to full ones here, in place) with what each
    is (`plan`), and the pixels per cm (N,) and field cm per pixel (N, 2, 2) at each: from the
    model's grid (`grid_lookup`), or s_default in every direction where grid is empty (no
    model). consts: the team patch's area (cm^2), the speck fraction, the ball's area (cm^2)
    and its least and most fraction."""
    for i in range(blobs.shape[0]):
        blobs[i, 0] *= step * step
        blobs[i, 1] *= step
        blobs[i, 2] *= step
    if grid.shape[0] > 0:
        s, jac = grid_lookup(grid, jac_grid, blobs[:, 1:], sx, sy)
    else:
        s = np.full(blobs.shape[0], s_default)
        jac = np.zeros((blobs.shape[0], 2, 2))
        for i in range(blobs.shape[0]):
            jac[i, 0, 0] = jac[i, 1, 1] = 1.0 / max(s_default, 1e-9)
    role = plan(kinds, blobs, s, ball_code, consts[0], consts[1], consts[2], consts[3],
                consts[4])
    return role, s, jac


@njit(**_JIT)
def fine_inputs(kinds, blobs, role, s, jac, seed_blob, seed_px, red, seed_bit, ball_r_cm,
                reach_cm):
    """What `fine` takes, in pixels reduced red times: the windows' points (the seeds
    seed_px, from blobs seed_blob, then the ball candidates, role -1), the seeds' team classes,
    pixels per cm and field cm per pixel, the ball candidates' pixels per cm and radius, and
    the windows' half size: the marker lies within reach_cm of its team patch's centre, the
    ball within 1.6 radii (plus a margin) of its blob's."""
    r = seed_blob.shape[0]
    balls = np.flatnonzero(role < 0)
    pts = np.empty((r + balls.shape[0], 2))
    off = (red - 1) / 2  # reduced pixel i covers full pixels red i .. red i + red - 1
    seed_cls = np.empty(r, np.int64)
    seed_s = np.empty(r)
    mj = np.empty((r, 2, 2))
    reach = 0.0
    for i in range(r):
        b = seed_blob[i]
        pts[i, 0], pts[i, 1] = (seed_px[i, 0] - off) / red, (seed_px[i, 1] - off) / red
        seed_cls[i] = kinds[b] & ~seed_bit
        seed_s[i] = s[b] / red
        mj[i] = jac[b] * red
        reach = max(reach, seed_s[i] * reach_cm + 1.5)
    ball_s = np.empty(balls.shape[0])
    ball_r = np.empty(balls.shape[0])
    for j in range(balls.shape[0]):
        b = balls[j]
        pts[r + j, 0], pts[r + j, 1] = (blobs[b, 1] - off) / red, (blobs[b, 2] - off) / red
        ball_s[j] = s[b] / red
        ball_r[j] = ball_r_cm * ball_s[j]
        reach = max(reach, ball_r[j] * 1.6 + 2)
    return pts, seed_cls, seed_s, mj, ball_s, ball_r, int(math.ceil(reach))


@njit(**_JIT)
def judge(t, f, team_area, id_area, votes_l, votes_r, lever, s, geo, limits):
    """Each pose's confidence, whether it is published, its id and its marker's centre.

    The confidence is the least of: the purity of each square's vote, how near the lever is
    to its length, and how near each patch's area is to its size (each as a ratio at most 1).
    geo as for `poses`; limits the team patch's and the two ID squares' areas in cm^2, the
    least and the most patch area (fractions of the expected), the least confidence."""
    lever_cm, a_team = geo[0], geo[2]
    team_cm2, id_cm2, lo, hi, min_conf = limits[0], limits[1], limits[2], limits[3], limits[4]
    r_n = t.shape[0]
    n_ids = votes_l.shape[1]
    conf = np.zeros(r_n)
    ok = np.zeros(r_n, np.bool_)
    ids = np.zeros(r_n, np.int64)
    centre = np.empty((r_n, 2))
    for i in range(r_n):
        kl, kr = np.argmax(votes_l[i]), np.argmax(votes_r[i])
        ids[i] = kl * n_ids + kr
        for d in range(2):
            centre[i, d] = t[i, d] - (f[i, d] - t[i, d]) * (a_team / lever_cm)
        sl, sr = votes_l[i].sum(), votes_r[i].sum()
        s2 = s[i] * s[i]
        team_ratio = team_area[i] / (team_cm2 * s2)
        id_ratio = id_area[i] / (id_cm2 * s2)
        if not (sl > 0 and sr > 0 and team_ratio > 0 and id_ratio > 0
                and np.isfinite(lever[i])):
            continue
        c = min(votes_l[i, kl] / sl, votes_r[i, kr] / sr, 1 - abs(lever[i] / lever_cm - 1),
                min(team_ratio, 1 / team_ratio), min(id_ratio, 1 / id_ratio))
        conf[i] = c
        ok[i] = (lo <= team_ratio <= hi and lo <= id_ratio <= hi and c >= min_conf
                 and np.isfinite(c))
    return conf, ok, ids, centre


@njit(**_JIT)
def select(ok, conf, centre, s, team_cls, ids, min_gap_cm):
    """The poses to publish, of those ok: two tops cannot overlap (centres closer than
    min_gap_cm mean that one pose was pulled onto a touching neighbour's patches, and the
    less certain one goes), and a pattern seen twice is neither (which is real would be a
    guess)."""
    keep = ok.copy()
    idx = np.flatnonzero(ok)
    for a in range(idx.shape[0]):
        for b in range(a + 1, idx.shape[0]):
            i, j = idx[a], idx[b]
            gap = math.hypot(centre[i, 0] - centre[j, 0], centre[i, 1] - centre[j, 1])
            if gap / s[i] < min_gap_cm:
                keep[i if conf[i] < conf[j] else j] = False
    twice = np.zeros(keep.shape[0], np.bool_)
    for i in range(keep.shape[0]):
        for j in range(i + 1, keep.shape[0]):
            if keep[i] and keep[j] and team_cls[i] == team_cls[j] and ids[i] == ids[j]:
                twice[i] = twice[j] = True
    return keep & ~twice


@njit(**_JIT)
def best_ball(mo, centres, s, r_px, robots, near_cm, last, k, lo, hi):
    """The best ball candidate (its index, or -1) and its score: area near the ball's (lo..hi
    of it) and round (a seam is long and thin), not on a robot's top (orange there is a
    misread marker), and near the last ball (`last` in full pixels; NaN: none).

    mo and centres from `ball_moments`; s pixels per cm and r_px the ball's radius at each;
    robots (R, 2) the robots' centres; all in pixels reduced k times."""
    best, best_score = -1, 0.0
    for i in range(mo.shape[0]):
        m0 = mo[i, 0]
        if not m0 > 0:
            continue
        mu, mv = mo[i, 1] / m0, mo[i, 2] / m0
        suu, svv = mo[i, 3] / m0 - mu * mu, mo[i, 4] / m0 - mv * mv
        suv = mo[i, 5] / m0 - mu * mv
        # roundness: the ratio of the second moments' eigenvalues
        tr, det = suu + svv, suu * svv - suv * suv
        disc = math.sqrt(max(tr * tr / 4 - det, 0.0))
        roundness = (tr / 2 - disc) / (tr / 2 + disc) if tr > 0 else 0.0
        ratio = m0 / (math.pi * r_px[i] ** 2)
        if not (lo <= ratio <= hi and roundness >= 0.35):
            continue
        cu, cv = centres[i, 0], centres[i, 1]
        on_robot = False
        for j in range(robots.shape[0]):
            if math.hypot(cu - robots[j, 0], cv - robots[j, 1]) < near_cm * s[i]:
                on_robot = True
        if on_robot:
            continue
        score = min(ratio, 1 / ratio) * min(1.0, roundness / 0.7)
        if np.isfinite(last[0]):  # (kept in full pixels: k may change)
            fu, fv = cu * k + (k - 1) / 2, cv * k + (k - 1) / 2
            jump_cm = math.hypot(fu - last[0], fv - last[1]) / max(s[i] * k, 1e-9)
            score = score / (1.0 + jump_cm / 50.0)
        if score > best_score:
            best, best_score = i, score
    return best, best_score


@njit(**_JIT)
def best_splits(ok, conf, alt_blob, alt_way):
    """Of the ways a merged blob was split (seed i came from blob alt_blob[i], -1: none,
    split the way alt_way[i]), keep the one whose patterns read best (mean confidence, -1 for
    a pattern not ok; the first way on a tie): the other ways' seeds are no longer ok.
    Returns how many seeds that set aside."""
    set_aside = 0
    for blob in np.unique(alt_blob):
        if blob < 0:
            continue
        members = np.flatnonzero(alt_blob == blob)
        ways = np.unique(alt_way[members])
        if ways.shape[0] < 2:
            continue
        best, best_score = -1, -np.inf
        for way in ways:
            total, count = 0.0, 0
            for i in members:
                if alt_way[i] == way:
                    total += conf[i] if ok[i] else -1.0
                    count += 1
            if total / count > best_score:
                best, best_score = way, total / count
        for i in members:
            if alt_way[i] != best:
                ok[i] = False
                set_aside += 1
    return set_aside


@njit(**_JIT)
def fine(src, corners, pts, r, n, lut, seed_bit, nominal, class_ids, seed_cls, s, mj,
         id_index, geo, limits, alt_blob, alt_way, min_gap_cm, ball_s, ball_r, ball_par,
         last_ball, k):
    """The fine stage in one call: the windows' colour fractions, then the robots' poses from
    the first r windows (seeds pts[:r]) and the ball from the others (candidates pts[r:]).

    src and corners as for `fractions`, in pixels reduced k times like everything here;
    class_ids the carpet's, the ball's and the lines' classes; seed_cls .. limits as for
    `poses` and `judge`; alt_blob and alt_way as for `best_splits`; min_gap_cm as for
    `select`; ball_s and ball_r the ball candidates' pixels per cm and radius; ball_par the
    distance from a robot's centre inside which orange is not the ball (cm) and the ball's
    least and most area (fractions of its own); last_ball in full pixels (NaN: none).

    Returns the published robots' rows (indices into the seeds); for M of them, (3 M + 1, 2)
    points: their markers' centres, their team patches' centroids (rear points), their front
    points, then the ball's centre (NaN: none); their confidences and ids; how many patterns
    were dropped; and the ball's candidate index (-1: none) and score."""
    bg, ball_id, line_id = class_ids[0], class_ids[1], class_ids[2]
    start, pdu, pdv, c1, c2, alpha = fractions(src, corners, n, lut, seed_bit, nominal, bg,
                                               ball_id, line_id)
    centre = np.rint(pts)  # each window's centre pixel
    t, f, ta, ia, vl, vr, lever = poses(start, pdu, pdv, c1, c2, alpha, centre[:r], pts[:r],
                                        seed_cls, s, mj, id_index, geo)
    conf, ok, ids, mid = judge(t, f, ta, ia, vl, vr, lever, s, geo, limits)
    set_aside = best_splits(ok, conf, alt_blob, alt_way)
    keep = np.flatnonzero(select(ok, conf, mid, s, seed_cls, ids, min_gap_cm))
    dropped = r - set_aside - keep.shape[0]
    m = keep.shape[0]
    out = np.full((3 * m + 1, 2), np.nan)
    for j in range(m):
        i = keep[j]
        for d in range(2):
            out[j, d], out[m + j, d], out[2 * m + j, d] = mid[i, d], t[i, d], f[i, d]
    best, score = -1, 0.0
    if pts.shape[0] > r:
        mo, cen = ball_moments(start, pdu, pdv, c1, c2, alpha, r, centre[r:], pts[r:], ball_r,
                               ball_id, line_id)
        best, score = best_ball(mo, cen, ball_s, ball_r, out[:m], ball_par[0], last_ball, k,
                                ball_par[1], ball_par[2])
        if best >= 0:
            out[3 * m, 0], out[3 * m, 1] = cen[best, 0], cen[best, 1]
    return keep, out, conf[keep], ids[keep], dropped, best, score


@njit(**_JIT)
def place(px, plane, camera_cm, z_cm, valid_mask, lo, hi, n):
    """A frame's mapped points in field cm, which of them count, and the robots' headings.

    px (N, 2) pixels and plane (N, 2) the model's field cm on the plane z = 0: the robots'
    centres, rear and front points (n each), then the ball's. Each is moved along its ray
    towards the camera's centre to its height z_cm (as `calib.mappers.parallax`). A point
    counts if it is finite, inside the field's box [lo, hi] and at a pixel of valid_mask (the
    model's fitted region; (0, 0): everywhere). Returns field (N, 2), inside (N,) and theta
    (n,) in rad, from the rear to the front point."""
    field = np.empty(plane.shape)
    inside = np.empty(px.shape[0], np.bool_)
    mh, mw = valid_mask.shape
    for i in range(px.shape[0]):
        shrink = 1.0 - z_cm[i] / camera_cm[2]
        x = camera_cm[0] + (plane[i, 0] - camera_cm[0]) * shrink
        y = camera_cm[1] + (plane[i, 1] - camera_cm[1]) * shrink
        field[i, 0], field[i, 1] = x, y
        ok = np.isfinite(x) and np.isfinite(y) and lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1]
        if ok and mh > 0:
            u, v = int(np.rint(px[i, 0])), int(np.rint(px[i, 1]))
            ok = 0 <= u < mw and 0 <= v < mh and valid_mask[v, u]
        inside[i] = ok
    theta = np.empty(n)
    for i in range(n):
        theta[i] = math.atan2(field[2 * n + i, 1] - field[n + i, 1],
                              field[2 * n + i, 0] - field[n + i, 0])
    return field, inside, theta


KERNELS = ("coarse", "candidates", "fine_inputs", "grid_lookup", "fine", "place")
_warm = False


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel the detector calls, for the argument
    types it passes, on tiny inputs: at start-up, so that no frame waits for it (a test checks
    that a detection compiles nothing more)."""
    global _warm
    if _warm:
        return
    t0 = time.monotonic()
    i8, u1 = np.int64, np.uint8
    lut = np.zeros(65536, u1)
    coarse(np.zeros((2, 4, 1), np.uint16)[:, ::2, 0], lut, 0x80)  # a strided view
    one, pt = np.ones(1), np.ones((1, 2))
    kinds, blobs = np.ones(1, u1), np.ones((1, 3))
    for grid in (np.ones((2, 2)), np.zeros((0, 0))):  # with a model and without
        role, s, jac = candidates(kinds, blobs, 2, grid, np.ones((2, 2, 2, 2)), 1.0, 1.0, 1.0,
                                  0x86, np.ones(5))
    fine_inputs(kinds, blobs, role, s, jac, np.zeros(1, i8), pt, 1, 0x80, 1.0, 1.0)
    grid_lookup(np.ones((2, 2)), np.ones((2, 2, 2, 2)), pt, 1.0, 1.0)
    id_index = np.full(256, -1, i8)
    id_index[3] = 0
    none = np.full(1, -1)
    fine(np.zeros((4, 4, 3), u1), np.zeros((2, 2), i8), np.ones((2, 2)), 1, 3, lut, 0x80,
         np.zeros((9, 3)), np.array([7, 6, 8]), np.ones(1, i8), one, np.eye(2)[None].copy(),
         id_index, np.ones(10), np.ones(5), none, none, 1.0, one, one, np.ones(3),
         np.full(2, np.nan), 1)
    box = np.ones(2)
    place(pt, pt, np.ones(3), one, np.ones((1, 1), np.bool_), box, box, 0)
    _warm = True
    took_s = time.monotonic() - t0
    if took_s > 2.0:  # compiled, not loaded: say why start-up waited
        log.info("detector kernels compiled in %.0f s (cached for later starts)", took_s)
