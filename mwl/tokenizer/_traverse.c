/* The patch loop of mwl.tokenizer.traversal in C (its "native" backend): the same rules, the same output.
 *
 * mwl/tokenizer/traversal.py is the reference and the fallback where this
 * extension is not built: its module docstring states the rules 1-8 that the
 * comments here cite by number (docs/tokenizer.md uses the same numbers), and
 * its _PatchLoop has one method per rule with the same name as the function
 * here. The tests check that both give the same sequence on every mesh they
 * generate. Inputs are the fan structure that traversal._Fans builds with numpy,
 * passed as contiguous buffers; the result is the same list of vertex ids with
 * PATCH (-1) markers.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;

#define PATCH (-1)
#define NO_FACE (-1) /* rings: no visited face after the last arc (the fan ends there) */

/* One patch candidate: its ring (improved) or its chains one after another (plain, rule 6). */
typedef struct {
    i64 *ring;
    Py_ssize_t ring_n;
    i64 *chain; /* plain: where each chain starts in ring */
    Py_ssize_t chain_n;
    i64 *span; /* fan positions [q0, q1) of the patch's faces, as pairs */
    Py_ssize_t span_n;
} Patch;

typedef struct {
    const i64 *offsets, *a, *b, *pos_a, *pos_b, *first_corner, *flat, *fan_starts;
    const uint8_t *manifold, *closed, *several;
    Py_ssize_t n_fan_starts;
    i64 n_faces;
    int improved;
    uint8_t *seen; /* per fan position: its face is visited */
    i64 *arc_i, *arc_j, *gap, *bound;
    i64 *a2, *b2;     /* a closed fan's a and b twice over (rule 3) */
    uint8_t *flags2;  /* and its visited flags */
    /* trails of a non-manifold center (rule 7) */
    i64 *edge_a, *edge_b, *key_vertex, *key_out, *key_surplus, *key_start, *key_left, *succ, *trail, *trail_start;
    i64 *table; /* open addressing: vertex -> key + 1, 0 when empty */
    i64 table_mask;
} State;

static inline void push(Patch *p, i64 v) { p->ring[p->ring_n++] = v; }

static inline void push_span(Patch *p, i64 q0, i64 q1) {
    p->span[2 * p->span_n] = q0;
    p->span[2 * p->span_n + 1] = q1;
    p->span_n++;
}

static inline void start_chain(Patch *p) { p->chain[p->chain_n++] = p->ring_n; }

static inline i64 max_of(const i64 *x, Py_ssize_t n) {
    i64 m = x[0];
    for (Py_ssize_t k = 1; k < n; k++)
        if (x[k] > m) m = x[k];
    return m;
}

/* Rule 8: the decoder closes the segment ring[segment:] implicitly: three rows or more, the first the highest. */
static inline int closes_implicitly(const Patch *p, Py_ssize_t segment) {
    Py_ssize_t n = p->ring_n - segment;
    return n >= 3 && p->ring[segment] == max_of(p->ring + segment, n);
}

static i64 key_of(State *s, i64 vertex, i64 *n_keys) {
    i64 h = (i64)(((uint64_t)vertex * 0x9E3779B97F4A7C15ull) >> 17) & s->table_mask;
    while (s->table[h]) {
        if (s->key_vertex[s->table[h] - 1] == vertex) return s->table[h] - 1;
        h = (h + 1) & s->table_mask;
    }
    i64 k = (*n_keys)++;
    s->table[h] = k + 1;
    s->key_vertex[k] = vertex;
    s->key_out[k] = 0;
    s->key_surplus[k] = 0;
    return k;
}

static void walk(State *s, i64 start, i64 *trail_n, i64 *n_trails) {
    s->trail_start[(*n_trails)++] = *trail_n;
    s->trail[(*trail_n)++] = s->key_vertex[start];
    i64 x = start;
    while (s->key_left[x]) {
        s->key_left[x]--;
        x = s->succ[s->key_start[x] + s->key_left[x]];
        s->trail[(*trail_n)++] = s->key_vertex[x];
    }
}

/* Rules 7 and 8, a center without a fan order: its link's unvisited edges as trails; plain, each its
   own chain; improved, one ring with the center between trails and a closed trail last (the decoder
   closes it, started at its highest vertex). */
static void non_manifold(State *s, i64 center, i64 lo, i64 hi, Patch *p) {
    i64 n_edges = 0, n_keys = 0;
    for (i64 q = lo; q < hi; q++)
        if (!s->seen[q]) {
            s->edge_a[n_edges] = key_of(s, s->a[q], &n_keys);
            s->edge_b[n_edges] = key_of(s, s->b[q], &n_keys);
            s->key_out[s->edge_a[n_edges]]++;
            s->key_surplus[s->edge_a[n_edges]]++;
            s->key_surplus[s->edge_b[n_edges]]--;
            n_edges++;
            push_span(p, q, q + 1);
        }
    i64 total = 0;
    for (i64 k = 0; k < n_keys; k++) {
        s->key_start[k] = total;
        total += s->key_out[k];
        s->key_left[k] = 0;
    }
    for (i64 e = 0; e < n_edges; e++) {
        i64 k = s->edge_a[e];
        s->succ[s->key_start[k] + s->key_left[k]++] = s->edge_b[e];
    }
    i64 trail_n = 0, n_trails = 0;
    for (i64 k = 0; k < n_keys; k++)
        for (i64 r = 0; r < s->key_surplus[k] && s->key_left[k]; r++) walk(s, k, &trail_n, &n_trails);
    for (i64 k = 0; k < n_keys; k++)
        while (s->key_left[k]) walk(s, k, &trail_n, &n_trails);
    for (i64 k = 0; k < n_keys; k++) { /* empty the table for the next call */
        i64 h = (i64)(((uint64_t)s->key_vertex[k] * 0x9E3779B97F4A7C15ull) >> 17) & s->table_mask;
        while (s->table[h]) {
            s->table[h] = 0;
            h = (h + 1) & s->table_mask;
        }
    }
    s->trail_start[n_trails] = trail_n;
    if (!s->improved) {
        for (i64 t = 0; t < n_trails; t++) {
            start_chain(p);
            for (i64 k = s->trail_start[t]; k < s->trail_start[t + 1]; k++) push(p, s->trail[k]);
        }
        return;
    }
    i64 closed = -1; /* the first closed trail goes last */
    for (i64 t = 0; t < n_trails && closed < 0; t++)
        if (s->trail[s->trail_start[t]] == s->trail[s->trail_start[t + 1] - 1]) closed = t;
    i64 last = closed >= 0 ? closed : n_trails - 1;
    for (i64 t = 0; t < n_trails; t++) {
        if (t == last) continue;
        for (i64 k = s->trail_start[t]; k < s->trail_start[t + 1]; k++) push(p, s->trail[k]);
        push(p, center);
    }
    const i64 *chain = s->trail + s->trail_start[last];
    i64 n = s->trail_start[last + 1] - s->trail_start[last];
    if (chain[0] == chain[n - 1]) {
        i64 top = 0;
        for (i64 k = 1; k < n; k++)
            if (chain[k] > chain[top]) top = k;
        for (i64 k = top; k < n - 1; k++) push(p, chain[k]);
        for (i64 k = 0; k < top; k++) push(p, chain[k]);
        return;
    }
    for (i64 k = 0; k < n; k++) push(p, chain[k]);
    i64 first = chain[0], end = chain[n - 1];
    if (n >= 3 && first == max_of(chain, n)) {
        for (i64 q = lo; q < hi; q++) /* an emitted face closes it already */
            if (s->seen[q] && ((s->a[q] == end && s->b[q] == first) || (s->a[q] == first && s->b[q] == end)))
                return;
        push(p, center);
    }
}

/* The runs [i, j) of unvisited positions in flags[j:stop] (the arcs of rule 3) appended to the arcs,
   and the visited faces before each to the gaps (rule 5; the first counts `gap` more); returns the
   new number of arcs. */
static i64 find_arcs(State *s, const uint8_t *flags, i64 j, i64 stop, i64 gap, i64 n_arcs) {
    i64 i = j;
    while (i < stop && flags[i]) i++;
    while (i < stop) {
        s->gap[n_arcs] = gap + i - j;
        gap = 0;
        j = i;
        while (j < stop && !flags[j]) j++;
        s->arc_i[n_arcs] = i;
        s->arc_j[n_arcs] = j;
        n_arcs++;
        i = j;
        while (i < stop && flags[i]) i++;
    }
    return n_arcs;
}

/* Rules 4, 5, 6 and 8: the rings of a manifold center's arcs (fa, fb: a and b of its fan), taken in
   order from arc `first` on, wrapping around. Each arc starts at its open end, a_i, b_i, ..., b_(j-1)
   (rule 4). Plain: every arc a chain of its own (rule 6). Improved: one ring, through a gap of one or
   two visited faces, else after the center (rule 5); the last segment gets a trailing center where
   the decoder would close it and the visited face after the last arc, (a_j, b_j) with
   b_j = closing_b (NO_FACE: the fan ends there), does not already (rule 8). */
static void rings(State *s, i64 center, const i64 *fa, const i64 *fb, i64 first, i64 n_arcs, i64 closing_b,
                  Patch *p) {
    Py_ssize_t segment = 0; /* where the last segment starts in the ring */
    for (i64 m = 0; m < n_arcs; m++) {
        i64 n = first + m < n_arcs ? first + m : first + m - n_arcs, i = s->arc_i[n];
        if (!s->improved) start_chain(p);
        else if (m > 0 && s->gap[n] == 2) push(p, fa[i - 1]); /* walk through both visited faces */
        else if (m > 0 && s->gap[n] > 2) {
            push(p, center);
            segment = p->ring_n;
        }
        push(p, fa[i]); /* after a gap of one this walks through it for free */
        for (i64 q = i; q < s->arc_j[n]; q++) push(p, fb[q]);
    }
    if (s->improved && closes_implicitly(p, segment) && closing_b != p->ring[segment]) push(p, center);
}

/* Rule 3, one open fan: its arcs in winding order; the first may start at the fan's open end. */
static void open_fan(State *s, i64 center, i64 lo, i64 hi, Patch *p) {
    i64 d = hi - lo, n_arcs = find_arcs(s, s->seen + lo, 0, d, 0, 0);
    for (i64 n = 0; n < n_arcs; n++) push_span(p, lo + s->arc_i[n], lo + s->arc_j[n]);
    i64 j = s->arc_j[n_arcs - 1];
    rings(s, center, s->a + lo, s->b + lo, 0, n_arcs, j < d ? s->b[lo + j] : NO_FACE, p);
}

/* Rules 4 and 8, a closed fan none of whose faces is visited: plain, the cycle repeats its first
   vertex; improved, it starts at its highest vertex without the repeat (the decoder closes it). */
static void whole_closed_fan(State *s, i64 lo, i64 hi, Patch *p) {
    const i64 *fb = s->b + lo;
    i64 d = hi - lo;
    push_span(p, lo, hi);
    if (!s->improved) {
        start_chain(p);
        push(p, fb[d - 1]);
        for (i64 q = 0; q < d; q++) push(p, fb[q]);
        return;
    }
    i64 top = 0;
    for (i64 q = 1; q < d; q++)
        if (fb[q] > fb[top]) top = q;
    for (i64 q = top; q < d; q++) push(p, fb[q]);
    for (i64 q = 0; q < top; q++) push(p, fb[q]);
}

/* Rule 3, one closed fan: a cycle when none of its faces is visited, else its arcs, walked once around
   the doubled fan from just after the first visited face and opened after the widest gap (rule 5: the
   narrow gaps are the ones the ring can walk through). */
static void closed_fan(State *s, i64 center, i64 lo, i64 hi, Patch *p) {
    const uint8_t *flags = s->seen + lo;
    i64 d = hi - lo, cut = 0;
    while (cut < d && !flags[cut]) cut++;
    if (cut == d) {
        whole_closed_fan(s, lo, hi, p);
        return;
    }
    for (int k = 0; k < 2; k++) { /* the doubled fan: position x is x mod d */
        memcpy(s->flags2 + k * d, flags, (size_t)d);
        memcpy(s->a2 + k * d, s->a + lo, (size_t)d * sizeof(i64));
        memcpy(s->b2 + k * d, s->b + lo, (size_t)d * sizeof(i64));
    }
    i64 stop = cut + 1 + d; /* position stop - 1 is that first visited face again */
    i64 n_arcs = find_arcs(s, s->flags2, cut + 1, stop, 0, 0);
    s->gap[0] += stop - s->arc_j[n_arcs - 1]; /* the trailing gap continues the first */
    i64 widest = 0;
    for (i64 n = 1; n < n_arcs; n++)
        if (s->gap[n] > s->gap[widest]) widest = n;
    for (i64 n = 0; n < n_arcs; n++) { /* back from the doubled fan */
        i64 i = s->arc_i[n], j = s->arc_j[n];
        if (j <= d) push_span(p, lo + i, lo + j);
        else if (i >= d) push_span(p, lo + i - d, lo + j - d);
        else {
            push_span(p, lo + i, hi);
            push_span(p, lo, lo + j - d);
        }
    }
    i64 last = (widest + n_arcs - 1) % n_arcs;
    rings(s, center, s->a2, s->b2, widest, n_arcs, s->b2[s->arc_j[last]], p);
}

/* Rule 3, a center where several open fans meet (a bowtie): fan by fan; a gap of 3 before each later
   fan's arcs makes them separators (rule 5), as arcs of different fans share no face. */
static void several_fans(State *s, i64 center, i64 lo, i64 hi, Patch *p) {
    Py_ssize_t k0 = 0, k1 = s->n_fan_starts, n_bounds = 0;
    { /* bisect the sorted fan starts for [lo, hi) */
        Py_ssize_t l = 0, r = s->n_fan_starts;
        while (l < r) {
            Py_ssize_t m = (l + r) / 2;
            if (s->fan_starts[m] < lo) l = m + 1; else r = m;
        }
        k0 = l;
        r = s->n_fan_starts;
        while (l < r) {
            Py_ssize_t m = (l + r) / 2;
            if (s->fan_starts[m] < hi) l = m + 1; else r = m;
        }
        k1 = l;
    }
    for (Py_ssize_t k = k0; k < k1; k++) s->bound[n_bounds++] = s->fan_starts[k] - lo;
    s->bound[n_bounds++] = hi - lo;
    i64 n_arcs = 0, fan_end = 0;
    for (Py_ssize_t n = 0; n + 1 < n_bounds; n++) {
        i64 found = n_arcs, from = s->bound[n], stop = s->bound[n + 1];
        n_arcs = find_arcs(s, s->seen + lo, from, stop, n == 0 ? from : 3, n_arcs);
        if (n_arcs > found) fan_end = stop; /* the end of the fan the last arc lies in */
    }
    for (i64 n = 0; n < n_arcs; n++) push_span(p, lo + s->arc_i[n], lo + s->arc_j[n]);
    i64 j = s->arc_j[n_arcs - 1];
    rings(s, center, s->a + lo, s->b + lo, 0, n_arcs, j < fan_end ? s->b[lo + j] : NO_FACE, p);
}

/* Rule 3: the patch of every unvisited face around `center`. */
static void patch(State *s, i64 center, Patch *p) {
    p->ring_n = p->chain_n = p->span_n = 0;
    i64 lo = s->offsets[center], hi = s->offsets[center + 1];
    if (!s->manifold[center]) non_manifold(s, center, lo, hi, p);
    else if (s->several[center]) several_fans(s, center, lo, hi, p);
    else if (s->closed[center]) closed_fan(s, center, lo, hi, p);
    else open_fan(s, center, lo, hi, p);
}

/* Rule 2: how many runs of unvisited faces a patch adds around its ring vertices.
   A vertex's runs are its fan positions k that are unvisited after a visited one
   (k - 1; before the first position of an open fan counts as visited, a closed
   fan wraps around), so marking position m changes only the terms at m and at
   m + 1: the sum of those changes, with the patch's positions marked 2 meanwhile. */
static i64 fragmentation(State *s, const Patch *p) {
    i64 change = 0;
    for (int pass = 0; pass < 3; pass++)
        for (Py_ssize_t k = 0; k < p->span_n; k++)
            for (i64 q = p->span[2 * k]; q < p->span[2 * k + 1]; q++) {
                i64 ends[2][2] = {{s->a[q], s->pos_a[q]}, {s->b[q], s->pos_b[q]}};
                for (int e = 0; e < 2; e++) {
                    i64 m = ends[e][1];
                    if (pass != 1) { /* mark, then unmark */
                        s->seen[m] = pass ? 0 : 2;
                        continue;
                    }
                    i64 v = ends[e][0], lo = s->offsets[v], hi = s->offsets[v + 1];
                    int cyclic = s->closed[v];
                    i64 before = m > lo ? m - 1 : cyclic ? hi - 1 : -1, after = m + 1 < hi ? m + 1 : cyclic ? lo : -1;
                    change -= before < 0 || s->seen[before] == 1; /* m started a run */
                    change += after >= 0 && s->seen[after] == 0;  /* m + 1 starts one now */
                }
            }
    return change;
}

/* How many faces around `c` are not visited yet. */
static inline i64 unvisited(const State *s, i64 c) {
    i64 n = 0;
    for (i64 q = s->offsets[c]; q < s->offsets[c + 1]; q++) n += !s->seen[q];
    return n;
}

/* Mark the patch's faces visited (1) or unvisited again (0), at all three corners. */
static void mark(State *s, const Patch *p, uint8_t value) {
    for (Py_ssize_t k = 0; k < p->span_n; k++)
        for (i64 q = p->span[2 * k]; q < p->span[2 * k + 1]; q++) {
            s->seen[q] = value;
            s->seen[s->pos_a[q]] = value;
            s->seen[s->pos_b[q]] = value;
        }
}

/* Rule 2: the rows a patch of n faces costs beyond one per face (BOS, center and ring, less the
   faces), plus the runs it leaves to later patches; may be negative. */
static inline i64 extra_rows(State *s, const Patch *p, i64 n) { return p->ring_n + 2 - n + fragmentation(s, p); }

/* Rule 2, the look-ahead: extra rows and faces of the cheapest patch that `face` could open. */
static void cheapest(State *s, i64 face, Patch *scratch, i64 *extra, i64 *faces) {
    double best = 0.0;
    for (int k = 0; k < 3; k++) {
        i64 center = s->flat[3 * face + k], n = unvisited(s, center);
        patch(s, center, scratch);
        i64 e = extra_rows(s, scratch, n);
        double cost = (double)e / (double)(n + 1);
        if (k == 0 || cost < best) {
            best = cost;
            *extra = e;
            *faces = n;
        }
    }
}

/* Rule 2, plain: the corner with the most unvisited faces, ties to the first. Returns the center;
   its patch is *p. */
static i64 plain_center(State *s, i64 face, Patch *p) {
    const i64 *c = s->flat + 3 * face;
    i64 n[3] = {unvisited(s, c[0]), unvisited(s, c[1]), unvisited(s, c[2])};
    i64 center = n[0] >= n[1] && n[0] >= n[2] ? c[0] : n[1] >= n[2] ? c[1] : c[2];
    patch(s, center, p);
    return center;
}

/* Rule 2, improved: the corner whose patch and the next patch after it cost the fewest extra rows per
   face (one step of look-ahead: a center that leaves the next face a poor choice is no bargain), ties
   to more faces of its own, then the first corner. Returns the center; its patch is patches[*best]
   (patches 0 and 1 take turns as the best so far and the one being scored, 2 is the look-ahead). */
static i64 improved_center(State *s, i64 face, Patch patches[3], int *best) {
    i64 center = -1, best_n = 0;
    double best_cost = 0.0;
    for (int k = 0; k < 3; k++) {
        i64 corner = s->flat[3 * face + k], n = unvisited(s, corner);
        Patch *candidate = &patches[center < 0 ? 0 : 1 - *best];
        patch(s, corner, candidate);
        i64 extra = extra_rows(s, candidate, n), pooled = n + 1;
        mark(s, candidate, 1); /* as if this patch were taken */
        i64 after = face + 1;
        while (after < s->n_faces && s->seen[s->first_corner[after]]) after++;
        if (after < s->n_faces) {
            i64 next_extra, next_faces;
            cheapest(s, after, &patches[2], &next_extra, &next_faces);
            extra += next_extra;
            pooled += next_faces + 1;
        }
        mark(s, candidate, 0);
        double cost = (double)extra / (double)pooled;
        if (center < 0 || cost < best_cost || (cost == best_cost && n > best_n)) {
            *best = (int)(candidate - patches);
            center = corner;
            best_cost = cost;
            best_n = n;
        }
    }
    return center;
}

typedef struct {
    i64 *v;
    Py_ssize_t n, cap;
} Out;

static int out_reserve(Out *o, Py_ssize_t extra) {
    if (o->n + extra <= o->cap) return 0;
    Py_ssize_t cap = o->cap ? o->cap : 1024;
    while (cap < o->n + extra) cap *= 2;
    i64 *v = realloc(o->v, (size_t)cap * sizeof(i64));
    if (!v) return -1;
    o->v = v;
    o->cap = cap;
    return 0;
}

static int emit(Out *o, i64 center, const Patch *p) {
    Py_ssize_t n_chains = p->chain_n ? p->chain_n : 1;
    if (out_reserve(o, p->ring_n + 2 * n_chains)) return -1;
    for (Py_ssize_t c = 0; c < n_chains; c++) {
        Py_ssize_t from = p->chain_n ? p->chain[c] : 0;
        Py_ssize_t to = p->chain_n && c + 1 < p->chain_n ? p->chain[c + 1] : p->ring_n;
        o->v[o->n++] = PATCH;
        o->v[o->n++] = center;
        memcpy(o->v + o->n, p->ring + from, (size_t)(to - from) * sizeof(i64));
        o->n += to - from;
    }
    return 0;
}

/* Rule 1: the first unvisited face in canonical order opens the next patch, until none is left. */
static int run(State *s, i64 max_degree, Out *out) {
    size_t D = (size_t)max_degree + 2;
    int ok = -1;
    i64 *block = calloc(52 * D, sizeof(i64));
    size_t table_size = 16;
    while (table_size < 8 * D) table_size *= 2;
    s->table = calloc(table_size, sizeof(i64));
    if (!block || !s->table) goto done;
    s->table_mask = (i64)table_size - 1;
    i64 *cursor = block;
#define TAKE(n) (cursor += (n), cursor - (n))
    s->arc_i = TAKE(D);
    s->arc_j = TAKE(D);
    s->gap = TAKE(D);
    s->bound = TAKE(D);
    s->a2 = TAKE(2 * D);
    s->b2 = TAKE(2 * D);
    s->flags2 = (uint8_t *)TAKE(D); /* 2 D bytes */
    s->edge_a = TAKE(D);
    s->edge_b = TAKE(D);
    s->key_vertex = TAKE(2 * D);
    s->key_out = TAKE(2 * D);
    s->key_surplus = TAKE(2 * D);
    s->key_start = TAKE(2 * D);
    s->key_left = TAKE(2 * D);
    s->succ = TAKE(D);
    s->trail = TAKE(2 * D);
    s->trail_start = TAKE(D);
    Patch patches[3]; /* the best candidate so far, the one being scored, the look-ahead */
    for (int k = 0; k < 3; k++) {
        patches[k].ring = TAKE(4 * D);
        patches[k].chain = TAKE(D);
        patches[k].span = TAKE(4 * D);
    }
#undef TAKE
    for (i64 face = 0; face < s->n_faces; face++) {
        if (s->seen[s->first_corner[face]]) continue;
        int best = 0;
        i64 center = s->improved ? improved_center(s, face, patches, &best) : plain_center(s, face, &patches[0]);
        if (emit(out, center, &patches[best])) goto done;
        mark(s, &patches[best], 1);
    }
    ok = 0;
done:
    free(block);
    free(s->table);
    return ok;
}

static const char *names[11] = {"flat", "offsets", "a", "b", "pos_a", "pos_b",
                                "first_corner", "fan_starts", "manifold", "closed", "several"};

static PyObject *traverse(PyObject *self, PyObject *args) {
    Py_buffer buf[11];
    int improved;
    memset(buf, 0, sizeof(buf));
    if (!PyArg_ParseTuple(args, "y*y*y*y*y*y*y*y*y*y*y*p", &buf[0], &buf[1], &buf[2], &buf[3], &buf[4], &buf[5],
                          &buf[6], &buf[7], &buf[8], &buf[9], &buf[10], &improved))
        return NULL;
    PyObject *result = NULL;
    Out out = {NULL, 0, 0};
    State s;
    memset(&s, 0, sizeof(s));
    Py_ssize_t n_corners = buf[0].len / 8, n_vertices = buf[1].len / 8 - 1;
    for (int k = 0; k < 11; k++) {
        Py_ssize_t want = k < 8 ? 8 : 1;
        Py_ssize_t count = k == 1 ? n_vertices + 1 : k == 6 ? n_corners / 3 : k == 7 ? buf[7].len / 8
                         : k >= 8 ? n_vertices : n_corners;
        if (buf[k].len != count * want || n_vertices < 0 || n_corners % 3) {
            PyErr_Format(PyExc_ValueError, "traverse: buffer %s has %zd bytes, not %zd", names[k], buf[k].len,
                         count * want);
            goto done;
        }
    }
    s.flat = buf[0].buf;
    s.offsets = buf[1].buf;
    s.a = buf[2].buf;
    s.b = buf[3].buf;
    s.pos_a = buf[4].buf;
    s.pos_b = buf[5].buf;
    s.first_corner = buf[6].buf;
    s.fan_starts = buf[7].buf;
    s.n_fan_starts = buf[7].len / 8;
    s.manifold = buf[8].buf;
    s.closed = buf[9].buf;
    s.several = buf[10].buf;
    s.improved = improved;
    s.n_faces = n_corners / 3;
    i64 max_degree = 0;
    for (Py_ssize_t v = 0; v < n_vertices; v++)
        if (s.offsets[v + 1] - s.offsets[v] > max_degree) max_degree = s.offsets[v + 1] - s.offsets[v];
    s.seen = calloc((size_t)n_corners + 1, 1);
    if (!s.seen) {
        PyErr_NoMemory();
        goto done;
    }
    int failed;
    Py_BEGIN_ALLOW_THREADS
    failed = run(&s, max_degree, &out);
    Py_END_ALLOW_THREADS
    if (failed) {
        PyErr_NoMemory();
        goto done;
    }
    result = PyList_New(out.n);
    if (!result) goto done;
    for (Py_ssize_t k = 0; k < out.n; k++) {
        PyObject *v = PyLong_FromLongLong(out.v[k]);
        if (!v) {
            Py_CLEAR(result);
            goto done;
        }
        PyList_SET_ITEM(result, k, v);
    }
done:
    free(s.seen);
    free(out.v);
    for (int k = 0; k < 11; k++) PyBuffer_Release(&buf[k]);
    return result;
}

static PyMethodDef methods[] = {
    {"traverse", traverse, METH_VARARGS,
     "traverse(flat, offsets, a, b, pos_a, pos_b, first_corner, fan_starts, manifold, closed, several, improved)"
     " -> list: the patch sequence of mwl.tokenizer.traversal, from its _Fans buffers."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_traverse",
                                    "C patch loop of mwl.tokenizer.traversal (same rules, same output).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__traverse(void) { return PyModule_Create(&module); }
