/* A reader for plain Wavefront OBJ text in C: the vertices and faces trimesh's OBJ loader reads from it.
 *
 * "Plain" is the dialect of meshes exported as bare geometry: ASCII, '\n' line ends, and only
 *   - "v X Y Z": exactly three decimal numbers ([+-]digits[.digits][(e|E)[+-]digits]),
 *   - "f A B C": exactly three positive 1-based vertex indices (no texture/normal refs),
 *   - "#" comments and empty lines,
 * the tokens separated by spaces. For such text trimesh (process=False) gives every v row in file
 * order, parsed by numpy's fromstring (CPython's correctly rounded PyOS_string_to_double, used
 * here too) and every f row in order; mwl.plain_obj then keeps the referenced vertices the way
 * trimesh does. Anything else (tabs, '\r', a backslash, non-ASCII bytes, "usemtl"/"mtllib"
 * anywhere, which trimesh finds even inside comments, other directives, quads, slashes, index 0,
 * no faces) returns None: the caller reads the file with trimesh.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <float.h>
#include <stdint.h>
#include <string.h>

static int contains(const char *data, Py_ssize_t n, const char *word) {
    size_t k = strlen(word);
    for (const char *p = data; (p = memchr(p, word[0], (size_t)(data + n - p))) != NULL; p++)
        if ((size_t)(data + n - p) >= k && memcmp(p, word, k) == 0) return 1;
    return 0;
}

static inline int is_digit(char c) { return c >= '0' && c <= '9'; }

/* Clinger's fast path, the one every correctly rounded reader takes first (CPython's _Py_dg_strtod
 * too): a number whose digits form an integer m <= 2^53 and whose decimal exponent e has |e| <= 22
 * is m * 10^e or m / 10^-e, one IEEE operation on two exact doubles, hence correctly rounded: the
 * double PyOS_string_to_double returns. 0 where it does not apply (the caller asks CPython). Only
 * with plain double evaluation (SSE2, not the x87's extended precision). */
#if defined(FLT_EVAL_METHOD) && FLT_EVAL_METHOD == 0
#define FAST_PATH 1
#else
#define FAST_PATH 0
#endif

static const double POWERS[23] = {1e0,  1e1,  1e2,  1e3,  1e4,  1e5,  1e6,  1e7,  1e8,  1e9,  1e10, 1e11,
                                  1e12, 1e13, 1e14, 1e15, 1e16, 1e17, 1e18, 1e19, 1e20, 1e21, 1e22};

static int fast_number(const char *p, const char *end, double *out) {
    if (!FAST_PATH) return 0;
    int negative = *p == '-';
    if (*p == '+' || *p == '-') p++;
    uint64_t m = 0;
    int digits = 0, e = 0; /* significant digits so far; decimal exponent of m's last digit */
    for (; is_digit(*p); p++) {
        if (m || *p != '0') digits++;
        if (digits > 16) return 0;
        m = 10 * m + (uint64_t)(*p - '0');
    }
    if (*p == '.')
        for (p++; is_digit(*p); p++) {
            if (m || *p != '0') digits++;
            if (digits > 16) return 0;
            m = 10 * m + (uint64_t)(*p - '0');
            e--;
        }
    if (*p == 'e' || *p == 'E') {
        p++;
        int sign = *p == '-' ? -1 : 1, x = 0;
        if (*p == '+' || *p == '-') p++;
        for (; is_digit(*p); p++) {
            if (x > 1000) return 0;
            x = 10 * x + (*p - '0');
        }
        e += sign * x;
    }
    if (p != end || m > ((uint64_t)1 << 53) || e < -22 || e > 22) return 0;
    double value = (double)m;
    value = e < 0 ? value / POWERS[-e] : value * POWERS[e];
    *out = negative ? -value : value;
    return 1;
}

/* The end of a decimal number token at p (the grammar above), or NULL. */
static const char *number_end(const char *p) {
    int digits = 0;
    if (*p == '+' || *p == '-') p++;
    while (is_digit(*p)) p++, digits++;
    if (*p == '.') {
        p++;
        while (is_digit(*p)) p++, digits++;
    }
    if (!digits) return NULL;
    if (*p == 'e' || *p == 'E') {
        p++;
        if (*p == '+' || *p == '-') p++;
        if (!is_digit(*p)) return NULL;
        while (is_digit(*p)) p++;
    }
    return p;
}

/* Three space-separated tokens after the directive, then optional spaces and the line end.
 * Floats (vertex) or 1-based indices (face); 0 when the line is not plain. */
static int row(const char **cursor, double *xyz, int64_t *abc) {
    const char *p = *cursor + 1;
    for (int k = 0; k < 3; k++) {
        if (*p != ' ') return 0;
        while (*p == ' ') p++;
        if (xyz) {
            const char *end = number_end(p);
            if (!end) return 0;
            if (!fast_number(p, end, &xyz[k])) {
                char *parsed;
                xyz[k] = PyOS_string_to_double(p, &parsed, NULL);
                if (xyz[k] == -1.0 && PyErr_Occurred()) {
                    PyErr_Clear();
                    return 0;
                }
                if (parsed != end) return 0;
            }
            p = end;
        } else {
            int64_t value = 0;
            int digits = 0;
            while (is_digit(*p) && digits < 18) value = 10 * value + (*p++ - '0'), digits++;
            if (!digits || is_digit(*p) || value == 0) return 0;
            abc[k] = value - 1;
        }
    }
    while (*p == ' ') p++;
    if (*p != '\n' && *p != '\0') return 0;
    *cursor = p;
    return 1;
}

static PyObject *read_plain(PyObject *self, PyObject *args) {
    PyObject *text;
    if (!PyArg_ParseTuple(args, "S", &text)) return NULL;
    const char *data = PyBytes_AS_STRING(text); /* NUL-terminated */
    Py_ssize_t n = PyBytes_GET_SIZE(text), n_v = 0, n_f = 0;
    for (Py_ssize_t k = 0; k < n; k++) {
        unsigned char c = (unsigned char)data[k];
        if (c >= 0x80 || c == 0 || c == '\r' || c == '\t' || c == '\\') Py_RETURN_NONE;
        if (k == 0 || data[k - 1] == '\n') {
            if (c == 'v') n_v++;
            if (c == 'f') n_f++;
        }
    }
    if (n_v == 0 || n_f == 0 || contains(data, n, "usemtl") || contains(data, n, "mtllib")) Py_RETURN_NONE;
    PyObject *vertices = PyByteArray_FromStringAndSize(NULL, n_v * 3 * (Py_ssize_t)sizeof(double));
    PyObject *faces = PyByteArray_FromStringAndSize(NULL, n_f * 3 * (Py_ssize_t)sizeof(int64_t));
    if (!vertices || !faces) goto fail;
    double *v = (double *)PyByteArray_AS_STRING(vertices);
    int64_t *f = (int64_t *)PyByteArray_AS_STRING(faces);
    Py_ssize_t i_v = 0, i_f = 0;
    for (const char *p = data; p < data + n; p++) { /* p: the start of a line */
        if (*p == '\n') continue;
        if (*p == '#') {
            const char *newline = memchr(p, '\n', (size_t)(data + n - p));
            if (!newline) break;
            p = newline;
            continue;
        }
        int ok = 0;
        if (*p == 'v' && i_v < n_v) ok = row(&p, v + 3 * i_v++, NULL);
        else if (*p == 'f' && i_f < n_f) ok = row(&p, NULL, f + 3 * i_f++);
        if (!ok) { /* not plain: trimesh decides */
            Py_DECREF(vertices);
            Py_DECREF(faces);
            Py_RETURN_NONE;
        }
        if (*p == '\0') break;
    }
    if (i_v != n_v || i_f != n_f) {
        Py_DECREF(vertices);
        Py_DECREF(faces);
        Py_RETURN_NONE;
    }
    return Py_BuildValue("(NN)", vertices, faces);
fail:
    Py_XDECREF(vertices);
    Py_XDECREF(faces);
    return NULL;
}

static PyMethodDef methods[] = {
    {"read_plain", read_plain, METH_VARARGS,
     "read_plain(text: bytes) -> (bytearray, bytearray) | None: float64 vertices [V, 3] and 0-based int64 "
     "faces [F, 3] of plain OBJ text (v, f and comment lines only), every row in file order; None otherwise."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_obj",
                                    "C reader of plain OBJ text (what trimesh reads from it).", -1, methods};

PyMODINIT_FUNC PyInit__obj(void) { return PyModule_Create(&module); }
