"""The fine stage's per-pixel work as compiled loops (numba).

Each window is a few hundred pixels, and the work on it is a chain of small steps (unmix a
seam, a disk, a centroid, an oriented mask, a vote). As numpy array operations that chain is
some 250 calls per frame, and their fixed cost alone (about 1 ms a frame here) is twice the
frame loop's whole budget at 640 x 480. As loops it is one call per stage, and the arithmetic
is a few tens of microseconds.

Conventions shared with `windows`: a window is row w of (W, P) arrays, P = n * n pixels in
row-major order, n = 2 half + 1, pixel (y, x) at offset (x - half, y - half) from the window's
centre `centre[w]` (integer pixels). Each pixel is a blend of class c1 (share alpha) and class
c2 (share 1 - alpha). Centroids are NaN where their weight is 0.

The functions are compiled on first use and cached on disk beside this file; `warm_up` does it
at start-up, so that the first frame is not the one that waits.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_JIT = {"cache": True, "nogil": True}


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
def unmix(col, cls, nominal, bg, ball_id):
    """Colour fractions (c1, c2, alpha) of each window's pixels; see `windows._unmix`.

    col (W, n, n, 3) uint8 BGR, cls (W, n, n) uint8 class ids (0 = unclassified), nominal
    (K, 3) the configured colour of each class, bg the carpet's class, ball_id the last marker
    class (classes 1..ball_id are the marker colours)."""
    nw, n = cls.shape[0], cls.shape[1]
    k = nominal.shape[0]
    p_n = n * n
    c1 = np.empty((nw, p_n), np.uint8)
    c2 = np.empty((nw, p_n), np.uint8)
    alpha = np.ones((nw, p_n), np.float32)
    img = np.empty((n, n), np.uint8)
    pure = np.empty((n, n), np.bool_)
    near = np.empty((n, n), np.bool_)  # a marker pixel or next to one
    mu = np.empty((k, 3))
    count = np.empty(k)
    nb = np.empty(4, np.int64)
    for w in range(nw):
        for y in range(n):
            for x in range(n):
                v = cls[w, y, x]
                # Unclassified pixels are blends at a marker's edge: their other end is the
                # window's background (the carpet), so they are counted as it.
                img[y, x] = bg if v == 0 else v
        mu[:] = 0.0
        count[:] = 0.0
        for y in range(n):
            for x in range(n):
                v = img[y, x]
                is_pure = True
                is_near = 1 <= v <= ball_id
                for dy, dx in ((-1, 0), (1, 0), (0, -1), (0, 1)):
                    yy, xx = y + dy, x + dx
                    if 0 <= yy < n and 0 <= xx < n:
                        o = img[yy, xx]
                        if o != v:
                            is_pure = False
                        if 1 <= o <= ball_id:
                            is_near = True
                pure[y, x] = is_pure
                near[y, x] = is_near
                # Class means from every pure marker pixel and every fifth pure pixel of the
                # rest (the background's mean hardly changes, and it is most of the window).
                if is_pure and (1 <= v <= ball_id or (w * p_n + y * n + x) % 5 == 0):
                    count[v] += 1.0
                    for ch in range(3):
                        mu[v, ch] += col[w, y, x, ch]
        for c in range(k):
            for ch in range(3):
                mu[c, ch] = mu[c, ch] / count[c] if count[c] > 0 else nominal[c, ch]
        for y in range(n):
            for x in range(n):
                p = y * n + x
                own = img[y, x]
                c1[w, p] = own
                c2[w, p] = own
                # Only blends with a marker colour matter (the carpet's speckle never does).
                if pure[y, x] or not near[y, x]:
                    continue
                # up, down, left, right; beyond the window, the pixel itself
                nb[0] = img[y - 1, x] if y > 0 else own
                nb[1] = img[y + 1, x] if y < n - 1 else own
                nb[2] = img[y, x - 1] if x > 0 else own
                nb[3] = img[y, x + 1] if x < n - 1 else own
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
                    dd, od, oo = 0.0, 0.0, 0.0
                    for ch in range(3):
                        off = col[w, y, x, ch] - mu[fa, ch]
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
                c1[w, p] = best_1
                c2[w, p] = best_2
                alpha[w, p] = best_a
    return c1, c2, alpha


@njit(**_JIT)
def _disk_centroid(wt, n, half, cu, cv, qu, qv, radius):
    """Weight and centroid of wt (P,) within radius of (qu, qv), all in absolute pixels."""
    m, su, sv = 0.0, 0.0, 0.0
    r2 = radius * radius
    for y in range(n):
        dv = y - half
        ev = cv + dv - qv
        for x in range(n):
            du = x - half
            eu = cu + du - qu
            if eu * eu + ev * ev < r2:
                wp = wt[y * n + x]
                m += wp
                su += wp * du
                sv += wp * dv
    if m > 0:
        return m, cu + su / m, cv + sv / m
    return m, np.nan, np.nan


@njit(**_JIT)
def poses(c1, c2, alpha, half, centre, seeds, team_cls, s, mj, id_index, geo):
    """Each robot's pose from its window; see `Detector._robots` for the steps.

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
    n = 2 * half + 1
    p_n = n * n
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
    tw = np.empty(p_n)
    iw = np.empty(p_n)
    bb = np.empty(p_n)
    front = np.empty(p_n, np.bool_)
    for i in range(r_n):
        cu, cv, si = centre[i, 0], centre[i, 1], s[i]
        m00, m01, m10, m11 = mj[i, 0, 0], mj[i, 0, 1], mj[i, 1, 0], mj[i, 1, 1]
        tc = team_cls[i]
        for p in range(p_n):
            a_, k1, k2 = alpha[i, p], c1[i, p], c2[i, p]
            tw[p] = (a_ if k1 == tc else 0.0) + (1.0 - a_ if k2 == tc else 0.0)
            iw[p] = (a_ if id_index[k1] >= 0 else 0.0) + (1.0 - a_ if id_index[k2] >= 0 else 0.0)
        # 0: the team patch's core around the seed, then the ID colour around that, pulled
        # towards its densest part (mean shift): a touching neighbour's ID squares are in the
        # first ring too, but they lose the second.
        _, tu, tv = _disk_centroid(tw, n, half, cu, cv, seeds[i, 0], seeds[i, 1], 2.2 * si)
        _, fu, fv = _disk_centroid(iw, n, half, cu, cv, tu, tv,
                                   (lever_cm + half_cm * 0.9) * si)
        m, gu, gv = _disk_centroid(iw, n, half, cu, cv, fu, fv, 0.8 * half_cm * math.sqrt(2) * si)
        if m > 0:
            fu, fv = gu, gv
        # 1, 2: oriented masks of the patches in the current pose (they keep touching robots
        # apart); the second pass starts from the first's pose. The masks reach most of a
        # pixel beyond the patch edges, for the partial pixels.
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
            for y in range(n):
                dv = y - half
                for x in range(n):
                    du = x - half
                    p = y * n + x
                    b = dbu * du + dbv * dv - b_off
                    bb[p] = b
                    front[p] = False
                    if abs(b - b_mid) > b_half:
                        continue
                    a = dau * du + dav * dv - a_off
                    if abs(a - ta_mid) <= ta_half:
                        ta += tw[p]
                        tsu += tw[p] * du
                        tsv += tw[p] * dv
                    if abs(a - fa_mid) <= fa_half:
                        front[p] = True
                        ia += iw[p]
                        isu += iw[p] * du
                        isv += iw[p] * dv
            tu, tv = (cu + tsu / ta, cv + tsv / ta) if ta > 0 else (np.nan, np.nan)
            fu, fv = (cu + isu / ia, cv + isv / ia) if ia > 0 else (np.nan, np.nan)
        team_area[i], id_area[i] = ta, ia
        # Votes: each ID colour's weight inside the left and the right square.
        for p in range(p_n):
            if front[p]:
                a_ = alpha[i, p]
                j1, j2 = id_index[c1[i, p]], id_index[c2[i, p]]
                if bb[p] > 0:
                    if j1 >= 0:
                        votes_l[i, j1] += a_
                    if j2 >= 0:
                        votes_l[i, j2] += 1.0 - a_
                else:
                    if j1 >= 0:
                        votes_r[i, j1] += a_
                    if j2 >= 0:
                        votes_r[i, j2] += 1.0 - a_
        kl, kr = np.argmax(votes_l[i]), np.argmax(votes_r[i])
        # Where the two squares differ in colour, the front point is the midpoint of each
        # colour's own centroid, not their joint centroid: a colour that compression or
        # lighting thins (magenta beside cyan) would pull the joint one sideways. Each colour
        # is taken in its own square and most of a pixel beyond the seam (a yellow-cyan seam
        # that blurs into light green is then not counted as the other one).
        ml = lsu = lsv = mr = rsu = rsv = 0.0
        for y in range(n):
            dv = y - half
            for x in range(n):
                p = y * n + x
                if not front[p]:
                    continue
                du = x - half
                a_ = alpha[i, p]
                j1, j2 = id_index[c1[i, p]], id_index[c2[i, p]]
                if bb[p] > -grow_b:
                    wl = (a_ if j1 == kl else 0.0) + (1.0 - a_ if j2 == kl else 0.0)
                    ml += wl
                    lsu += wl * du
                    lsv += wl * dv
                if bb[p] < grow_b:
                    wr = (a_ if j1 == kr else 0.0) + (1.0 - a_ if j2 == kr else 0.0)
                    mr += wr
                    rsu += wr * du
                    rsv += wr * dv
        if kl != kr and ml > 0 and mr > 0:
            fu = cu + (lsu / ml + rsu / mr) / 2
            fv = cv + (lsv / ml + rsv / mr) / 2
        t_out[i, 0], t_out[i, 1], f_out[i, 0], f_out[i, 1] = tu, tv, fu, fv
        lu, lv = fu - tu, fv - tv
        lever[i] = math.hypot(m00 * lu + m01 * lv, m10 * lu + m11 * lv)
    return t_out, f_out, team_area, id_area, votes_l, votes_r, lever


@njit(**_JIT)
def ball_moments(c1, c2, alpha, half, centre, pts, r_px, ball_id, line_id):
    """For each ball candidate: (B, 6) sums of the orange within 1.5 radii of its coarse
    centre times [1, du, dv, du^2, dv^2, du dv] (offsets from the window's centre), and (B, 2)
    its centre (see `Detector._ball`)."""
    b_n = pts.shape[0]
    n = 2 * half + 1
    p_n = n * n
    mo = np.zeros((b_n, 6))
    out = np.empty((b_n, 2))
    ow = np.empty(p_n)
    ww = np.empty(p_n)
    for i in range(b_n):
        cu, cv, r = centre[i, 0], centre[i, 1], r_px[i]
        for p in range(p_n):
            a_, k1, k2 = alpha[i, p], c1[i, p], c2[i, p]
            ow[p] = (a_ if k1 == ball_id else 0.0) + (1.0 - a_ if k2 == ball_id else 0.0)
            ww[p] = (a_ if k1 == line_id else 0.0) + (1.0 - a_ if k2 == line_id else 0.0)
        r2 = (1.5 * r) ** 2
        for y in range(n):
            dv = y - half
            for x in range(n):
                du = x - half
                eu, ev = cu + du - pts[i, 0], cv + dv - pts[i, 1]
                if eu * eu + ev * ev < r2:
                    wp = ow[y * n + x]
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
            for y in range(n):
                dv = y - half
                for x in range(n):
                    du = x - half
                    eu, ev = cu + du - qu, cv + dv - qv
                    e2 = eu * eu + ev * ev
                    wp = (ow[y * n + x] if e2 < ro2 else 0.0) + (ww[y * n + x] if e2 < rw2
                                                                  else 0.0)
                    m += wp
                    su += wp * du
                    sv += wp * dv
            if m > 0:
                qu, qv = cu + su / m, cv + sv / m
        out[i, 0], out[i, 1] = qu, qv
    return mo, out


def warm_up() -> None:
    """Compile (or load from the disk cache) every kernel on a tiny input."""
    coarse(np.zeros((2, 4), np.uint16)[:, ::2], np.zeros(65536, np.uint8), 0x80)  # (a view)
    col = np.zeros((1, 3, 3, 3), np.uint8)
    cls = np.ones((1, 3, 3), np.uint8)
    c1, c2, alpha = unmix(col, cls, np.zeros((9, 3)), np.uint8(7), np.uint8(6))
    centre = np.ones((1, 2))
    poses(c1, c2, alpha, 1, centre, centre, np.ones(1, np.int64), np.ones(1),
          np.eye(2)[None].copy(), np.full(256, -1, np.int64), np.ones(10))
    ball_moments(c1, c2, alpha, 1, centre, centre, np.ones(1), 6, 8)
