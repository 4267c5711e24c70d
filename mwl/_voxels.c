/* The exact surface voxeliser of mwl.voxels in C (its "native" backend): the same points, the same cells.
 *
 * mwl/voxels.py is the reference and the fallback where this extension is not
 * built: its module docstring states the method, and _z_dominant_cells,
 * _plane_crossings and _lattice_points compute the candidate points that this
 * file computes one triangle at a time, with the same floating-point
 * operations in the same order (built with -ffp-contract=off: no fused
 * multiply-add), so every candidate point, every column's z-range and hence
 * every cell is bit for bit the one numpy finds. The tests check both on
 * random, grid-aligned and real meshes.
 *
 * Per triangle (coordinates permuted so its dominant normal axis is z):
 *   - candidates: its vertices; the crossings of its edges with the integer
 *     x- and y-planes (an edge lying in such a plane adds its far end); the
 *     lattice points on the cut of each y-plane, between the cut's ends (the
 *     crossings of that plane with the smallest and the largest x; first and
 *     last among ties, as numpy's stable lexsort orders them);
 *   - each candidate widens the z-range of the closed columns it lies in
 *     (one to four: a point on a column boundary belongs to both sides);
 *   - each touched column adds the cells of its z-range (a z on a cell
 *     boundary also touches the cell below).
 * The cells (and every referenced vertex's cell) go into an occupancy bitset of
 * R^3 bits, read out in increasing linear index: np.unique(axis=0) order.
 * numpy groups candidates by the key (triangle * R + x) * R + y, so one whose x
 * or y rounds up to R (an edge ending at a vertex at nextafter(R, 0)) counts in
 * another column, possibly of the next triangle: that is emulated too (put).
 *
 * Returns None, and the numpy path decides, for what numpy would treat in its
 * own way: face indices outside [0, V), coordinates outside [0, R] (NaN
 * included; voxelize_surface's grid lies in [0, R)), a candidate beyond the
 * carrying emulated below, or a resolution int16 cannot hold.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef int64_t i64;

typedef struct {
    i64 R;
    double *zlo, *zhi; /* per column of the permuted grid: z-range; zlo > zhi when untouched */
    int32_t *touched_x, *touched_y; /* columns touched by the current triangle */
    i64 n_touched;
    double (*left)[3], (*right)[3]; /* per y-plane: the ends of the current triangle's cut */
    uint8_t *has;                   /* per y-plane: the cut has an end */
    double *row;                    /* the z of one cut's lattice points */
    uint64_t *bits;                 /* occupancy, R^3 bits */
    int perm[3];                    /* permuted axis j is original axis perm[j] */
    i64 stride[3];                  /* of permuted axis j in the linear cell index (x * R + y) * R + z */
    int bad;                        /* a candidate outside what the emulation below covers: give up */
    int oom;                        /* out of memory */
    /* numpy keys a candidate by (triangle * R + x) * R + y; a candidate rounded onto the grid's far
     * side (x or y = R, from a vertex at nextafter(R, 0)) so lands in a column of the next triangle
     * of the same dominant axis (or of the triangle after the last one): carried there */
    int32_t *carry_x, *carry_y, *next_x, *next_y;
    double *carry_z, *next_z;
    i64 n_carry, n_next, capacity;
} State;

#if defined(__GNUC__) || defined(__clang__)
#define INLINE static inline __attribute__((always_inline))
#else
#define INLINE static inline
#endif

/* floor and ceil as integers, inline (libm's are calls); exact for the finite, grid-sized values
 * here. floor(x) - ceil(x) + 1 etc. are the same integers numpy computes in doubles. */
INLINE i64 ifloor(double x) {
    i64 i = (i64)x;
    return i - (x < (double)i);
}

INLINE i64 iceil(double x) {
    i64 i = (i64)x;
    return i + (x > (double)i);
}

/* Widen column (cx, cy)'s z-range by z; a column's first touch also lists it (branch-free: the
 * ranges are min/max instructions, the list always written and advanced only on the first touch). */
INLINE void touch(State *s, i64 cx, i64 cy, double z) {
    i64 c = cx * s->R + cy;
    double lo = s->zlo[c], hi = s->zhi[c];
    s->touched_x[s->n_touched] = (int32_t)cx;
    s->touched_y[s->n_touched] = (int32_t)cy;
    s->n_touched += lo > hi; /* untouched: +inf > -inf */
    s->zlo[c] = z < lo ? z : lo;
    s->zhi[c] = z > hi ? z : hi;
}

/* Twice the room for carried candidates (both buffers, as they swap); 1 when out of memory. */
static int grow(State *s) {
    size_t size = 2 * (size_t)s->capacity * sizeof(int32_t);
    int32_t **buffers[4] = {&s->carry_x, &s->carry_y, &s->next_x, &s->next_y};
    for (int k = 0; k < 4; k++) {
        int32_t *p = realloc(*buffers[k], size);
        if (!p) {
            s->oom = 1;
            return 1;
        }
        *buffers[k] = p;
    }
    double **z[2] = {&s->carry_z, &s->next_z};
    for (int k = 0; k < 2; k++) {
        double *p = realloc(*z[k], 2 * (size_t)s->capacity * sizeof(double));
        if (!p) {
            s->oom = 1;
            return 1;
        }
        *z[k] = p;
    }
    s->capacity *= 2;
    return 0;
}

/* The column (cx, cy), cx, cy in [0, R], of numpy's key (triangle * R + cx) * R + cy: in the current
 * triangle's grid, or (cx or cy = R: the key wraps) carried into the next triangle's. */
INLINE void put(State *s, i64 cx, i64 cy, double z) {
    i64 R = s->R;
    if (cy == R) cx++, cy = 0;
    if (cx < R) {
        touch(s, cx, cy, z);
        return;
    }
    if (cx >= 2 * R) {
        s->bad = 1;
        return;
    }
    if (s->n_next == s->capacity && grow(s)) return;
    s->next_x[s->n_next] = (int32_t)(cx - R);
    s->next_y[s->n_next] = (int32_t)cy;
    s->next_z[s->n_next++] = z;
}

/* Two candidates at once: column (cx, cy) widened by their z-range [lo, hi]. */
INLINE void put2(State *s, i64 cx, i64 cy, double lo, double hi) {
    if (cx < s->R && cy < s->R) {
        i64 c = cx * s->R + cy;
        double a = s->zlo[c], b = s->zhi[c];
        s->touched_x[s->n_touched] = (int32_t)cx;
        s->touched_y[s->n_touched] = (int32_t)cy;
        s->n_touched += a > b;
        s->zlo[c] = lo < a ? lo : a;
        s->zhi[c] = hi > b ? hi : b;
        return;
    }
    put(s, cx, cy, lo);
    put(s, cx, cy, hi);
}

/* One candidate point (permuted coordinates): the closed columns it lies in. */
INLINE void candidate(State *s, const double *p) {
    if (!(p[0] >= 0 && p[0] < (double)(s->R + 1) && p[1] >= 0 && p[1] < (double)(s->R + 1))) {
        s->bad = 1;
        return;
    }
    i64 ix = (i64)p[0], iy = (i64)p[1]; /* floor: they are >= 0 */
    int on_x = p[0] == (double)ix && ix > 0, on_y = p[1] == (double)iy && iy > 0;
    put(s, ix, iy, p[2]);
    if (on_x) put(s, ix - 1, iy, p[2]);
    if (on_y) put(s, ix, iy - 1, p[2]);
    if (on_x && on_y) put(s, ix - 1, iy - 1, p[2]);
}

/* A crossing of the y-plane p[1] (an integer): the ends of that plane's cut (lexsort by x, stable). */
INLINE void cut_end(State *s, const double *p) {
    i64 plane = (i64)p[1];
    if (plane < 0 || plane > s->R) {
        s->bad = 1;
        return;
    }
    if (!s->has[plane]) {
        s->has[plane] = 1;
        memcpy(s->left[plane], p, sizeof(double[3]));
        memcpy(s->right[plane], p, sizeof(double[3]));
        return;
    }
    if (p[0] < s->left[plane][0]) memcpy(s->left[plane], p, sizeof(double[3]));   /* first of the smallest */
    if (p[0] >= s->right[plane][0]) memcpy(s->right[plane], p, sizeof(double[3])); /* last of the largest */
}

/* _plane_crossings for one triangle and one axis (0: x, 1: y): crossings first, then in-plane far ends. */
static void crossings(State *s, const double t[3][3], int axis) {
    for (int pass = 0; pass < 2; pass++) {
        for (int k = 0; k < 3; k++) {
            const double *a = t[k], *b = t[(k + 1) % 3];
            double lo = a[axis] < b[axis] ? a[axis] : b[axis], hi = a[axis] > b[axis] ? a[axis] : b[axis];
            double first = (double)iceil(lo);
            i64 count = ifloor(hi) - iceil(lo) + 1;
            double delta = b[axis] - a[axis];
            if (pass == 1) { /* the edge lies in the plane: its far end is a crossing too */
                if (delta == 0)
                    for (i64 o = 0; o < count; o++) {
                        candidate(s, b);
                        if (axis == 1) cut_end(s, b);
                    }
                continue;
            }
            for (i64 o = 0; o < count; o++) {
                double plane = first + (double)o, p[3];
                double u = delta != 0 ? (plane - a[axis]) / delta : 0.0;
                for (int c = 0; c < 3; c++) p[c] = a[c] + u * (b[c] - a[c]);
                p[axis] = plane;
                candidate(s, p);
                if (axis == 1) cut_end(s, p);
            }
        }
    }
}

/* _lattice_points for one triangle: the integer x between the ends of each y-plane's cut. */
static void lattice(State *s, i64 plane_lo, i64 plane_hi) {
    for (i64 plane = plane_lo; plane <= plane_hi; plane++) {
        if (!s->has[plane]) continue;
        s->has[plane] = 0;
        const double *l = s->left[plane], *r = s->right[plane];
        i64 first = iceil(l[0]), count = ifloor(r[0]) - first + 1;
        if (count <= 0) continue;
        if (first < 0 || first + count - 1 > s->R) {
            s->bad = 1;
            return;
        }
        double x0 = (double)first, width = r[0] - l[0], *z = s->row;
        for (i64 o = 0; o < count; o++) { /* the point (x, plane, z): its y is l[1] + u * 0 = plane */
            double x = x0 + (double)o;
            double u = width != 0 ? (x - l[0]) / width : 0.0;
            z[o] = l[2] + u * (r[2] - l[2]);
        }
        /* the point at integer x lies in the closed columns x and x - 1 (x > 0) of the rows plane
         * and plane - 1 (plane > 0): column cx gets the z of the points cx and cx + 1 */
        for (i64 cx = first > 0 ? first - 1 : 0; cx < first + count; cx++) {
            i64 o = cx - first;
            double lo, hi;
            if (o < 0) lo = hi = z[0];
            else if (o + 1 == count) lo = hi = z[o];
            else lo = z[o] < z[o + 1] ? z[o] : z[o + 1], hi = z[o] > z[o + 1] ? z[o] : z[o + 1];
            put2(s, cx, plane, lo, hi);
            if (plane > 0) put2(s, cx, plane - 1, lo, hi);
        }
    }
}

static inline i64 clip(i64 v, i64 R) { return v < 0 ? 0 : v >= R ? R - 1 : v; }

static inline void mark(State *s, i64 x, i64 y, i64 z) {
    i64 R = s->R, index = (clip(x, R) * R + clip(y, R)) * R + clip(z, R);
    s->bits[index >> 6] |= (uint64_t)1 << (index & 63);
}

/* The touched columns' cells (z-range widened down at a cell boundary, clipped to the grid), then the
 * columns reset. */
static void emit(State *s) {
    i64 R = s->R;
    for (i64 n = 0; n < s->n_touched; n++) {
        i64 cx = s->touched_x[n], cy = s->touched_y[n], c = cx * R + cy;
        double z_low = s->zlo[c], z_high = s->zhi[c];
        i64 k_low = ifloor(z_low), k_high = ifloor(z_high);
        if ((double)k_low == z_low && k_low > 0) k_low--;
        k_low = clip(k_low, R), k_high = clip(k_high, R);
        i64 index = cx * s->stride[0] + cy * s->stride[1] + k_low * s->stride[2];
        for (i64 k = k_low; k <= k_high; k++, index += s->stride[2])
            s->bits[index >> 6] |= (uint64_t)1 << (index & 63);
        s->zlo[c] = INFINITY;
        s->zhi[c] = -INFINITY;
    }
    s->n_touched = 0;
}

/* The first axis of the largest |component| of np.cross(v1 - v0, v2 - v0) (np.argmax of its abs). */
static int dominant_axis(const double *grid, const i64 *face) {
    const double *v0 = grid + 3 * face[0], *v1 = grid + 3 * face[1], *v2 = grid + 3 * face[2];
    double d1[3], d2[3], n[3];
    for (int c = 0; c < 3; c++) {
        d1[c] = v1[c] - v0[c];
        d2[c] = v2[c] - v0[c];
    }
    n[0] = d1[1] * d2[2] - d1[2] * d2[1];
    n[1] = d1[2] * d2[0] - d1[0] * d2[2];
    n[2] = d1[0] * d2[1] - d1[1] * d2[0];
    int axis = 0;
    if (fabs(n[1]) > fabs(n[axis])) axis = 1;
    if (fabs(n[2]) > fabs(n[axis])) axis = 2;
    return axis;
}

/* What the previous triangle's candidates carried into this triangle's columns; then this one's carry. */
static void take_carry(State *s) {
    for (i64 n = 0; n < s->n_carry; n++) touch(s, s->carry_x[n], s->carry_y[n], s->carry_z[n]);
    int32_t *x = s->carry_x, *y = s->carry_y;
    double *z = s->carry_z;
    s->carry_x = s->next_x, s->carry_y = s->next_y, s->carry_z = s->next_z, s->n_carry = s->n_next;
    s->next_x = x, s->next_y = y, s->next_z = z, s->n_next = 0;
}

/* One triangle whose dominant axis (set in s->perm) is last: _z_dominant_cells for it alone. */
static void triangle(State *s, const double *grid, const i64 *face) {
    double t[3][3];
    for (int k = 0; k < 3; k++)
        for (int j = 0; j < 3; j++) t[k][j] = grid[3 * face[k] + s->perm[j]];
    for (int k = 0; k < 3; k++) candidate(s, t[k]);
    crossings(s, t, 0);
    crossings(s, t, 1);
    double y_lo = fmin(t[0][1], fmin(t[1][1], t[2][1])), y_hi = fmax(t[0][1], fmax(t[1][1], t[2][1]));
    i64 plane_lo = iceil(y_lo), plane_hi = ifloor(y_hi);
    if (plane_lo < 0) plane_lo = 0;
    if (plane_hi > s->R) plane_hi = s->R;
    lattice(s, plane_lo, plane_hi);
}

static int popcount64(uint64_t w) {
#if defined(__GNUC__) || defined(__clang__)
    return __builtin_popcountll(w);
#else
    int n = 0;
    for (; w; w &= w - 1) n++;
    return n;
#endif
}

static int lowest_bit(uint64_t w) {
#if defined(__GNUC__) || defined(__clang__)
    return __builtin_ctzll(w);
#else
    int n = 0;
    for (; !(w & 1); w >>= 1) n++;
    return n;
#endif
}

/* 0: done; 1: out of memory; 2: a case for the numpy path. */
static int run(State *s, const double *grid, Py_ssize_t n_vertices, const i64 *faces, Py_ssize_t n_faces) {
    i64 R = s->R;
    for (Py_ssize_t k = 0; k < 3 * n_vertices; k++) /* _to_grid's range (NaN fails too): no overflow below */
        if (!(grid[k] >= 0 && grid[k] <= (double)R)) return 2;
    for (Py_ssize_t k = 0; k < 3 * n_faces; k++)
        if (faces[k] < 0 || faces[k] >= n_vertices) return 2;
    size_t columns = (size_t)(R * R), words = (size_t)((R * R * R + 63) / 64);
    s->zlo = malloc(columns * sizeof(double));
    s->zhi = malloc(columns * sizeof(double));
    s->touched_x = malloc((columns + 1) * sizeof(int32_t)); /* + 1: touch writes one past the list */
    s->touched_y = malloc((columns + 1) * sizeof(int32_t));
    s->left = malloc((size_t)(R + 1) * sizeof(double[3]));
    s->right = malloc((size_t)(R + 1) * sizeof(double[3]));
    s->has = calloc((size_t)(R + 1), 1);
    s->row = malloc((size_t)(R + 2) * sizeof(double));
    s->bits = calloc(words, sizeof(uint64_t));
    s->capacity = 4 * (R + 8);
    s->carry_x = malloc((size_t)s->capacity * sizeof(int32_t));
    s->carry_y = malloc((size_t)s->capacity * sizeof(int32_t));
    s->next_x = malloc((size_t)s->capacity * sizeof(int32_t));
    s->next_y = malloc((size_t)s->capacity * sizeof(int32_t));
    s->carry_z = malloc((size_t)s->capacity * sizeof(double));
    s->next_z = malloc((size_t)s->capacity * sizeof(double));
    if (!s->zlo || !s->zhi || !s->touched_x || !s->touched_y || !s->left || !s->right || !s->has || !s->row || !s->bits ||
        !s->carry_x || !s->carry_y || !s->next_x || !s->next_y || !s->carry_z || !s->next_z)
        return 1;
    for (size_t c = 0; c < columns; c++) {
        s->zlo[c] = INFINITY;
        s->zhi[c] = -INFINITY;
    }
    uint8_t *axis = malloc((size_t)n_faces + 1);
    if (!axis) return 1;
    for (Py_ssize_t f = 0; f < n_faces; f++) axis[f] = (uint8_t)dominant_axis(grid, faces + 3 * f);
    for (int a = 0; a < 3 && !s->bad && !s->oom; a++) { /* like numpy: the triangles of one dominant axis in order */
        s->perm[0] = (a + 1) % 3, s->perm[1] = (a + 2) % 3, s->perm[2] = a;
        for (int j = 0; j < 3; j++) s->stride[j] = s->perm[j] == 0 ? R * R : s->perm[j] == 1 ? R : 1;
        for (Py_ssize_t f = 0; f < n_faces && !s->bad && !s->oom; f++) {
            if (axis[f] != a) continue;
            triangle(s, grid, faces + 3 * f);
            take_carry(s);
            emit(s);
        }
        take_carry(s); /* carried past the last triangle: numpy's key names no triangle, still a column */
        emit(s);
    }
    free(axis);
    if (s->oom) return 1;
    if (s->bad) return 2;
    for (Py_ssize_t k = 0; k < 3 * n_faces; k++) { /* every referenced vertex's cell */
        const double *v = grid + 3 * faces[k];
        mark(s, ifloor(v[0]), ifloor(v[1]), ifloor(v[2]));
    }
    return 0;
}

static PyObject *voxelize(PyObject *self, PyObject *args) {
    Py_buffer grid, faces;
    Py_ssize_t R;
    if (!PyArg_ParseTuple(args, "y*y*n", &grid, &faces, &R)) return NULL;
    PyObject *result = NULL;
    State s;
    memset(&s, 0, sizeof(s));
    s.R = R;
    if (grid.len % 24 || faces.len % 24) {
        PyErr_SetString(PyExc_ValueError, "voxelize: grid must be float64 [V, 3] and faces int64 [F, 3]");
        goto done;
    }
    if (R < 1 || R > 32767) {
        result = Py_NewRef(Py_None);
        goto done;
    }
    int status;
    Py_BEGIN_ALLOW_THREADS
    status = run(&s, grid.buf, grid.len / 24, faces.buf, faces.len / 24);
    Py_END_ALLOW_THREADS
    if (status == 1) {
        PyErr_NoMemory();
        goto done;
    }
    if (status == 2) {
        result = Py_NewRef(Py_None);
        goto done;
    }
    size_t words = (size_t)((R * R * R + 63) / 64);
    Py_ssize_t m = 0;
    for (size_t w = 0; w < words; w++) m += popcount64(s.bits[w]);
    result = PyByteArray_FromStringAndSize(NULL, m * 3 * (Py_ssize_t)sizeof(int16_t));
    if (!result) goto done;
    int16_t *out = (int16_t *)PyByteArray_AS_STRING(result);
    i64 x = 0, y = 0, row = 0; /* the cell index of (x, y, 0): rows advance without a division */
    for (size_t w = 0; w < words; w++) {
        for (uint64_t bits = s.bits[w]; bits; bits &= bits - 1) {
            i64 index = (i64)(w * 64) + lowest_bit(bits);
            while (index >= row + R) {
                row += R;
                if (++y == R) y = 0, x++;
            }
            *out++ = (int16_t)x;
            *out++ = (int16_t)y;
            *out++ = (int16_t)(index - row);
        }
    }
done:
    free(s.zlo);
    free(s.zhi);
    free(s.touched_x);
    free(s.touched_y);
    free(s.left);
    free(s.right);
    free(s.has);
    free(s.row);
    free(s.bits);
    free(s.carry_x);
    free(s.carry_y);
    free(s.next_x);
    free(s.next_y);
    free(s.carry_z);
    free(s.next_z);
    PyBuffer_Release(&grid);
    PyBuffer_Release(&faces);
    return result;
}

static PyMethodDef methods[] = {
    {"voxelize", voxelize, METH_VARARGS,
     "voxelize(grid, faces, resolution) -> bytearray | None: the int16 [M, 3] cells of "
     "mwl.voxels.voxelize_surface from float64 grid coordinates [V, 3] and int64 faces [F, 3]; "
     "None where the numpy path must decide."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_voxels",
                                    "C surface voxeliser of mwl.voxels (same candidate points, same cells).",
                                    -1, methods};

PyMODINIT_FUNC PyInit__voxels(void) { return PyModule_Create(&module); }
