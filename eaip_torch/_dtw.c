/* The open-end DTW dynamic programme of eaip_torch.phase, as one compiled loop.
 *
 * last_row(a, b, out, n_batch, n_a, n_b, n_dim, b_shared) fills out (n_batch, n_b) with the
 * last row D[n_a - 1, :] of the accumulated cost of sequences a (n_batch, n_a, n_dim) against
 * b (n_batch or 1, n_b, n_dim), with squared Euclidean point costs:
 *
 *     D[0, j] = sum_{l <= j} c[0, l],
 *     D[i, j] = c[i, j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1]).
 *
 * All buffers are C-contiguous float64. The point cost is summed from exact coordinate
 * differences (never |a|^2 + |b|^2 - 2 a.b). The GIL is released while it runs. Without this
 * module, eaip_torch.phase runs the same programme as vectorised row scans (identical up to
 * rounding); this loop only removes the per-row interpreter overhead.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <stdlib.h>

/* c[j] = |a - b_j|^2 for j < n_b, from bt = b transposed (d, n_b): the loop over j is
 * contiguous, so the compiler vectorises it (and, where it can build an AVX2 clone, runs it
 * 4 wide on the CPUs that have AVX2, chosen at load time). */
#if defined(__GNUC__) && !defined(__clang__) && defined(__x86_64__) && defined(__linux__)
__attribute__((target_clones("avx2", "default")))
#endif
static void cost_row(const double *restrict a, const double *restrict bt, double *restrict c,
                     Py_ssize_t n_b, Py_ssize_t d)
{
    for (Py_ssize_t j = 0; j < n_b; j++)
        c[j] = 0.0;
    for (Py_ssize_t k = 0; k < d; k++) {
        const double ak = a[k], *bk = bt + k * n_b;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            double e = ak - bk[j];
            c[j] += e * e;
        }
    }
}

static inline double min2(double x, double y) { return x < y ? x : y; }

/* one pair: a (n_a, d), bt (d, n_b); row (n_b) receives D[n_a - 1, :]; c: scratch (8 n_b).
 *
 * D[i, j] = c[i, j] + min(D[i-1, j], D[i-1, j-1], D[i, j-1]) is a chain along j whose links
 * (a min and an add) wait on each other. Eight rows are swept together: row i+g at column j
 * needs row i+g-1 at j and j-1, both ready by then, so eight chains overlap in the core's
 * pipeline (a wavefront). The arithmetic is that of the plain recursion, term for term. */
static void one_pair(const double *a, const double *bt, double *row, double *c, Py_ssize_t n_a,
                     Py_ssize_t n_b, Py_ssize_t d)
{
    cost_row(a, bt, c, n_b, d);
    double acc = 0.0;
    for (Py_ssize_t j = 0; j < n_b; j++) {
        acc += c[j];
        row[j] = acc;
    }
    Py_ssize_t i = 1;
    for (; i + 8 <= n_a; i += 8) {
        double *cc[8];
        for (int g = 0; g < 8; g++) {
            cc[g] = c + g * n_b;
            cost_row(a + (i + g) * d, bt, cc[g], n_b, d);
        }
        const double *c0 = cc[0], *c1 = cc[1], *c2 = cc[2], *c3 = cc[3];
        const double *c4 = cc[4], *c5 = cc[5], *c6 = cc[6], *c7 = cc[7];
        /* l_g = D[i+g, j-1]; diag = D[i-1, j-1] */
        double l0 = INFINITY, l1 = INFINITY, l2 = INFINITY, l3 = INFINITY, diag = INFINITY;
        double l4 = INFINITY, l5 = INFINITY, l6 = INFINITY, l7 = INFINITY;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            double up = row[j];
            double n0 = c0[j] + min2(min2(up, diag), l0);
            double n1 = c1[j] + min2(min2(n0, l0), l1);
            double n2 = c2[j] + min2(min2(n1, l1), l2);
            double n3 = c3[j] + min2(min2(n2, l2), l3);
            double n4 = c4[j] + min2(min2(n3, l3), l4);
            double n5 = c5[j] + min2(min2(n4, l4), l5);
            double n6 = c6[j] + min2(min2(n5, l5), l6);
            double n7 = c7[j] + min2(min2(n6, l6), l7);
            diag = up;
            l0 = n0;
            l1 = n1;
            l2 = n2;
            l3 = n3;
            l4 = n4;
            l5 = n5;
            l6 = n6;
            l7 = n7;
            row[j] = n7;
        }
    }
    for (; i < n_a; i++) {
        cost_row(a + i * d, bt, c, n_b, d);
        double left = INFINITY, diag = INFINITY;
        for (Py_ssize_t j = 0; j < n_b; j++) {
            double up = row[j];
            left = c[j] + min2(min2(up, diag), left);
            diag = up;
            row[j] = left;
        }
    }
}

/* b (nb, n_b, d) -> bt (nb, d, n_b) */
static void transpose(const double *b, double *bt, Py_ssize_t nb, Py_ssize_t n_b, Py_ssize_t d)
{
    for (Py_ssize_t q = 0; q < nb; q++)
        for (Py_ssize_t j = 0; j < n_b; j++)
            for (Py_ssize_t k = 0; k < d; k++)
                bt[q * d * n_b + k * n_b + j] = b[q * n_b * d + j * d + k];
}

static PyObject *last_row(PyObject *self, PyObject *args)
{
    Py_buffer a, b, out;
    Py_ssize_t n_batch, n_a, n_b, d;
    int b_shared;
    (void)self;
    if (!PyArg_ParseTuple(args, "y*y*w*nnnnp", &a, &b, &out, &n_batch, &n_a, &n_b, &d,
                          &b_shared))
        return NULL;
    PyObject *result = NULL;
    Py_ssize_t nb_b = b_shared ? 1 : n_batch;
    if (n_batch < 0 || n_a < 1 || n_b < 1 || d < 0) {
        PyErr_Format(PyExc_ValueError, "last_row: bad sizes n_batch=%zd n_a=%zd n_b=%zd d=%zd",
                     n_batch, n_a, n_b, d);
        goto done;
    }
    if (a.len != (Py_ssize_t)sizeof(double) * n_batch * n_a * d ||
        b.len != (Py_ssize_t)sizeof(double) * nb_b * n_b * d ||
        out.len != (Py_ssize_t)sizeof(double) * n_batch * n_b) {
        PyErr_Format(PyExc_ValueError,
                     "last_row: buffer sizes %zd, %zd, %zd bytes do not match float64 "
                     "(%zd, %zd, %zd), (%zd, %zd, %zd) and (%zd, %zd)",
                     a.len, b.len, out.len, n_batch, n_a, d, nb_b, n_b, d, n_batch, n_b);
        goto done;
    }
    double *c = (double *)malloc(sizeof(double) * (size_t)(8 * n_b + nb_b * n_b * d));
    if (c == NULL) {
        PyErr_NoMemory();
        goto done;
    }
    const double *pa = (const double *)a.buf, *pb = (const double *)b.buf;
    double *po = (double *)out.buf;
    Py_BEGIN_ALLOW_THREADS
    double *bt = c + 8 * n_b;
    transpose(pb, bt, nb_b, n_b, d);
    for (Py_ssize_t k = 0; k < n_batch; k++)
        one_pair(pa + k * n_a * d, bt + (b_shared ? 0 : k * n_b * d), po + k * n_b, c, n_a, n_b,
                 d);
    Py_END_ALLOW_THREADS
    free(c);
    Py_INCREF(Py_None);
    result = Py_None;
done:
    PyBuffer_Release(&a);
    PyBuffer_Release(&b);
    PyBuffer_Release(&out);
    return result;
}

static PyMethodDef methods[] = {
    {"last_row", last_row, METH_VARARGS,
     "last_row(a, b, out, n_batch, n_a, n_b, n_dim, b_shared): the last open-end DTW row."},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dtw", NULL, -1, methods};

PyMODINIT_FUNC PyInit__dtw(void) { return PyModule_Create(&module); }
