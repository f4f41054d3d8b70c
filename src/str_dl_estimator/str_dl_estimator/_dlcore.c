/*
 * str_dl_estimator._dlcore: the loops of the learning (learning.py) and of Eq. 6's box sums
 * (estimator.py), in C.
 *
 * W is the weight matrix (N, k) of a lattice of shape m_0 x ... x m_{n-1} (C order, node
 * major: the k outputs of a node are contiguous).  A sample's box activation S_loc is the
 * outer product left (x) right of its factors over the dimensions [0, h) and [h, n), on
 * the box that starts at start (L_d nodes per dimension).  Terms are given grouped by box:
 * order[lo[g] .. lo[g+1]) are the rows of group g, all on one box.
 *
 *   scatter:  W[box] += sum_j coef_j S_loc_j (x) U_j      (terms with coef_j != 0)
 *             and touched[box] = 1 for the groups with any mark_j
 *   read:     out_j = W[box]^T S_loc_j                       (every row j; read_f: left and
 *             right formed here from the packed factors)
 *   solve_k:  a chunk's Eqs. 3-4 by forward substitution, the kernel entries
 *             S_loc(x_k) . S_loc(x_p) formed from the 1-D factors in the loop
 *   excitation: max of each node's activation over the samples
 *
 * The box is walked in place, row by row (a row: the L_{n-1} nodes of the last dimension
 * with their k outputs, contiguous in W), each row loaded once per group.  Sums run in a
 * fixed order: a row's value for one sample in `read` does not depend on the other rows of
 * its group (a run and any prefix of it give the same numbers), and no result depends on
 * the thread count.  The avx2/FMA clone of a loop contracts products into fused
 * multiply-adds (-ffp-contract=fast), the baseline clone does not: the two agree to
 * rounding.  The buffers come through the buffer protocol (C-contiguous numpy arrays);
 * every size and box position is checked here, so a wrong call raises instead of writing out
 * of bounds.  The GIL is released in the loops.
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <pthread.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#define MAX_DIM 16

/* 4 doubles (GCC vector extension: one AVX register in the avx2 clone, two SSE2 ones in the
 * baseline one); loads and stores through memcpy (unaligned) */
typedef double v4 __attribute__((vector_size(32)));

static inline v4 ld4(const double *p) {
    v4 v;
    memcpy(&v, p, sizeof(v));
    return v;
}

static inline void st4(double *p, v4 v) { memcpy(p, &v, sizeof(v)); }

/* x in all 4 lanes; a macro, not an inline function: a vector built in a helper without
 * the clone's target attribute is lowered for the baseline ISA (two instructions per
 * broadcast in the avx2 clone instead of one vbroadcastsd) */
#define bc4(x) ({ const double bc4_ = (x); (v4){bc4_, bc4_, bc4_, bc4_}; })

/* the cache lines of n doubles at p, ahead of use (the rows of a box are scattered over W:
 * without it every row waits for memory) */
static inline void prefetch_row(const double *p, Py_ssize_t n, int write) {
    const char *c = (const char *)p, *e = (const char *)(p + n);
    for (; c < e; c += 64) {
        if (write)
            __builtin_prefetch(c, 1, 3);
        else
            __builtin_prefetch(c, 0, 3);
    }
    __builtin_prefetch(e - 1, write, 3);
}

typedef struct {
    Py_buffer b;
    int held;
} buf_t;

static int get_buf(const char *fn, PyObject *obj, buf_t *out, int writable, Py_ssize_t nbytes,
                   Py_ssize_t itemsize, const char *name) {
    int flags = PyBUF_C_CONTIGUOUS | PyBUF_FORMAT | (writable ? PyBUF_WRITABLE : 0);
    if (PyObject_GetBuffer(obj, &out->b, flags) != 0) {
        PyErr_Clear();
        PyErr_Format(PyExc_TypeError, "_dlcore.%s: %s must be a C-contiguous%s array", fn,
                     name, writable ? " writable" : "");
        return -1;
    }
    out->held = 1;
    if (out->b.itemsize != itemsize || (nbytes >= 0 && out->b.len != nbytes)) {
        PyErr_Format(PyExc_ValueError,
                     "_dlcore.%s: %s has %zd bytes of %zd-byte items, expected %zd bytes of "
                     "%zd-byte items", fn, name, out->b.len, out->b.itemsize, nbytes, itemsize);
        return -1;
    }
    return 0;
}

static void release_all(buf_t *bufs, size_t count) {
    for (size_t i = 0; i < count; i++)
        if (bufs[i].held)
            PyBuffer_Release(&bufs[i].b);
}

typedef struct {
    void (*fn)(void *);
    void *arg;
} task_t;

static void *task_main(void *p) {
    task_t *t = p;
    t->fn(t->arg);
    return NULL;
}

/* fn(a0), and fn(a1) when nw == 2 (in a second thread, or here after a0 if no thread can
 * be started), with the GIL released */
static void run_workers(void (*fn)(void *), void *a0, void *a1, int nw) {
    Py_BEGIN_ALLOW_THREADS
    pthread_t th;
    task_t t = {fn, a1};
    if (nw < 2) {
        fn(a0);
    } else if (pthread_create(&th, NULL, task_main, &t) != 0) {
        fn(a0);
        fn(a1);
    } else {
        fn(a0);
        pthread_join(th, NULL);
    }
    Py_END_ALLOW_THREADS
}

/* The geometry shared by both loops. */
typedef struct {
    Py_ssize_t n, h, k, la, lb, Ll, rowlen, rows_r, L0, la0, m0, sumL;
    int64_t stride[MAX_DIM];
    int64_t *off_l;     /* (la,) node offsets of the left indices */
    int64_t *off_r;     /* (rows_r,) node offsets of the right rows (last dimension: 0) */
} geo_t;

static void geo_free(geo_t *g) {
    free(g->off_l);
    free(g->off_r);
}

/* shape (n,), L (n,) int64; h = (n + 1) // 2 as learning._half_products splits */
static int geo_init(const char *fn, geo_t *g, const int64_t *shape, const int64_t *L,
                    Py_ssize_t n, Py_ssize_t k) {
    memset(g, 0, sizeof(*g));
    if (n < 1 || n > MAX_DIM || k < 1) {
        PyErr_Format(PyExc_ValueError, "_dlcore.%s: need 1 <= n <= %d and k >= 1, got n=%zd, "
                     "k=%zd", fn, MAX_DIM, n, k);
        return -1;
    }
    for (Py_ssize_t d = 0; d < n; d++)
        if (L[d] < 1 || shape[d] < L[d]) {
            PyErr_Format(PyExc_ValueError, "_dlcore.%s: a box of %lld nodes does not fit the "
                         "%lld nodes of dimension %zd", fn, (long long)L[d],
                         (long long)shape[d], d);
            return -1;
        }
    g->n = n;
    g->k = k;
    g->h = (n + 1) / 2;
    int64_t acc = 1;
    for (Py_ssize_t d = n - 1; d >= 0; d--) {
        g->stride[d] = acc;
        acc *= shape[d];
    }
    g->la = 1;
    for (Py_ssize_t d = 0; d < g->h; d++)
        g->la *= L[d];
    g->lb = 1;
    for (Py_ssize_t d = g->h; d < n; d++)
        g->lb *= L[d];
    /* the right part holds the last dimension, except for n = 1 (no right part) */
    g->Ll = g->h < n ? L[n - 1] : 1;
    g->rows_r = g->lb / g->Ll;
    g->L0 = L[0];
    g->la0 = g->la / L[0];                              /* left indices per node of dim 0 */
    g->m0 = shape[0];
    g->sumL = 0;
    for (Py_ssize_t d = 0; d < n; d++)
        g->sumL += L[d];
    g->rowlen = g->Ll * k;
    g->off_l = malloc(sizeof(int64_t) * (size_t)g->la);
    g->off_r = malloc(sizeof(int64_t) * (size_t)g->rows_r);
    if (!g->off_l || !g->off_r) {
        geo_free(g);
        PyErr_NoMemory();
        return -1;
    }
    for (Py_ssize_t i = 0; i < g->la; i++) {           /* C order over dimensions [0, h) */
        Py_ssize_t rem = i;
        int64_t off = 0;
        for (Py_ssize_t d = g->h - 1; d >= 0; d--) {
            off += (rem % L[d]) * g->stride[d];
            rem /= L[d];
        }
        g->off_l[i] = off;
    }
    for (Py_ssize_t i = 0; i < g->rows_r; i++) {       /* C order over [h, n - 1) */
        Py_ssize_t rem = i;
        int64_t off = 0;
        for (Py_ssize_t d = n - 2; d >= g->h; d--) {
            off += (rem % L[d]) * g->stride[d];
            rem /= L[d];
        }
        g->off_r[i] = off;
    }
    return 0;
}

/* Common argument checks: starts inside the lattice, order a permutation index into 0..J-1,
 * lo increasing from 0 to J. */
static int check_groups(const char *fn, const int64_t *starts, const int64_t *shape,
                        const int64_t *L, Py_ssize_t n, Py_ssize_t J, const int64_t *order,
                        const int64_t *lo, Py_ssize_t G) {
    if (G < 0 || lo[0] != 0 || lo[G] != J) {
        PyErr_Format(PyExc_ValueError, "_dlcore.%s: group bounds must run from 0 to %zd", fn, J);
        return -1;
    }
    for (Py_ssize_t g = 0; g < G; g++)
        if (lo[g + 1] <= lo[g]) {
            PyErr_Format(PyExc_ValueError, "_dlcore.%s: group %zd is empty or reversed", fn, g);
            return -1;
        }
    for (Py_ssize_t i = 0; i < J; i++) {
        int64_t j = order[i];
        if (j < 0 || j >= J) {
            PyErr_Format(PyExc_ValueError, "_dlcore.%s: order[%zd] = %lld is outside 0..%zd",
                         fn, i, (long long)j, J - 1);
            return -1;
        }
        for (Py_ssize_t d = 0; d < n; d++) {
            int64_t st = starts[j * n + d];
            if (st < 0 || st > shape[d] - L[d]) {
                PyErr_Format(PyExc_ValueError, "_dlcore.%s: the box of row %lld starts at %lld "
                             "in dimension %zd, outside 0..%lld", fn, (long long)j,
                             (long long)st, d, (long long)(shape[d] - L[d]));
                return -1;
            }
        }
    }
    for (Py_ssize_t g = 0; g < G; g++) {               /* one box per group */
        const int64_t *s0 = starts + order[lo[g]] * n;
        for (Py_ssize_t i = lo[g] + 1; i < lo[g + 1]; i++)
            if (memcmp(s0, starts + order[i] * n, sizeof(int64_t) * (size_t)n) != 0) {
                PyErr_Format(PyExc_ValueError, "_dlcore.%s: group %zd holds rows on different "
                             "boxes", fn, g);
                return -1;
            }
    }
    return 0;
}

static inline int64_t base_of(const geo_t *g, const int64_t *start) {
    int64_t b = 0;
    for (Py_ssize_t d = 0; d < g->n; d++)
        b += start[d] * g->stride[d];
    return b;
}

/* The arguments both box loops start with: the lattice shape (B[0]), the box sizes (B[1]),
 * the (J, k) array that sets J and k (B[2]: U of scatter, out of read); then the geometry
 * and W (B[3], N x k).  0, or -1 with the error set. */
static int box_args(const char *fn, PyObject *osh, PyObject *oL, PyObject *ojk, int jk_writable,
                    PyObject *oW, int W_writable, buf_t *B, geo_t *g, Py_ssize_t *J) {
    if (get_buf(fn, osh, &B[0], 0, -1, 8, "shape"))
        return -1;
    Py_ssize_t n = B[0].b.len / 8;
    if (get_buf(fn, oL, &B[1], 0, n * 8, 8, "L")
        || get_buf(fn, ojk, &B[2], jk_writable, -1, 8, jk_writable ? "out" : "U"))
        return -1;
    const int64_t *shape = B[0].b.buf, *L = B[1].b.buf;
    Py_ssize_t k = B[2].b.ndim == 2 ? B[2].b.shape[1] : 0;
    *J = B[2].b.ndim == 2 ? B[2].b.shape[0] : 0;
    if (geo_init(fn, g, shape, L, n, k))
        return -1;
    Py_ssize_t N = 1;
    for (Py_ssize_t d = 0; d < n; d++)
        N *= shape[d];
    return get_buf(fn, oW, &B[3], W_writable, N * k * 8, 8, "W");
}

/* ---- scatter ------------------------------------------------------------------------- */

typedef struct {
    const geo_t *g;
    double *W;
    uint8_t *touched;                  /* (N,) or NULL */
    const uint8_t *mark;               /* (J,) or NULL */
    const int64_t *starts, *order, *lo;
    const double *left, *right, *U, *coef;
    Py_ssize_t G;
    double *ru, *lq, *v;               /* scratch: (J_g, lb * k), (J_g,), (rowlen,) */
    Py_ssize_t *sel;                   /* scratch: (J_g,) */
    int64_t a0_lo, a0_hi;              /* this worker's nodes: dimension-0 index in [lo, hi) */
} scat_t;

__attribute__((target_clones("arch=x86-64-v3", "default")))
void dl_scatter(scat_t *s) {
    const geo_t *g = s->g;
    const Py_ssize_t k = g->k, la = g->la, lb = g->lb, rowlen = g->rowlen;
    for (Py_ssize_t gi = 0; gi < s->G; gi++) {
        const Py_ssize_t a = s->lo[gi], b = s->lo[gi + 1];
        const int64_t *start = s->starts + s->order[a] * g->n;
        const int64_t base = base_of(g, start);
        /* the left indices of this worker's dimension-0 nodes (il is C order, dim 0 first) */
        const int64_t i0a = s->a0_lo - start[0] > 0 ? s->a0_lo - start[0] : 0;
        const int64_t i0b = s->a0_hi - start[0] < g->L0 ? s->a0_hi - start[0] : g->L0;
        if (i0b <= i0a)
            continue;
        const Py_ssize_t il0 = (Py_ssize_t)(i0a * g->la0), il1 = (Py_ssize_t)(i0b * g->la0);
        if (s->touched) {
            int any = 0;
            for (Py_ssize_t i = a; i < b; i++)
                any |= s->mark[s->order[i]] != 0;
            if (any)
                for (Py_ssize_t il = il0; il < il1; il++)
                    for (Py_ssize_t rr = 0; rr < g->rows_r; rr++)
                        memset(s->touched + base + g->off_l[il] + g->off_r[rr], 1,
                               (size_t)g->Ll);
        }
        Py_ssize_t J = 0;                              /* the terms with coef != 0 */
        for (Py_ssize_t i = a; i < b; i++) {
            int64_t j = s->order[i];
            double c = s->coef[j];
            if (c == 0.0)
                continue;
            double *ru = s->ru + J * lb * k;           /* right (x) (coef U) */
            const double *rj = s->right + j * lb, *uj = s->U + j * k;
            for (Py_ssize_t ir = 0; ir < lb; ir++)
                for (Py_ssize_t o = 0; o < k; o++)
                    ru[ir * k + o] = rj[ir] * (c * uj[o]);
            s->sel[J++] = (Py_ssize_t)j;
        }
        if (J == 0)
            continue;
        /* W(il, rr)[t] += sum_q left_q[il] ru_q[rr, t], q in order, then added to W */
        const Py_ssize_t lbk = lb * k;
        for (Py_ssize_t il = il0; il < il1; il++) {
            double *lq = s->lq;
            for (Py_ssize_t q = 0; q < J; q++)
                lq[q] = s->left[s->sel[q] * la + il];
            for (Py_ssize_t rr = 0; rr < g->rows_r; rr++) {
                double *w = s->W + (base + g->off_l[il] + g->off_r[rr]) * k;
                if (il + 2 < il1)                      /* two rows ahead in this dimension */
                    prefetch_row(s->W + (base + g->off_l[il + 2] + g->off_r[rr]) * k, rowlen, 1);
                const double *r0 = s->ru + rr * rowlen;
                Py_ssize_t t = 0;
                for (; t + 24 <= rowlen; t += 24) {          /* 6 independent sums */
                    v4 c[6];
                    for (int i = 0; i < 6; i++)
                        c[i] = bc4(lq[0]) * ld4(r0 + t + 4 * i);
                    for (Py_ssize_t q = 1; q < J; q++) {
                        const v4 l = bc4(lq[q]);
                        for (int i = 0; i < 6; i++)
                            c[i] += l * ld4(r0 + q * lbk + t + 4 * i);
                    }
                    for (int i = 0; i < 6; i++)
                        st4(w + t + 4 * i, ld4(w + t + 4 * i) + c[i]);
                }
                for (; t + 8 <= rowlen; t += 8) {
                    v4 a0 = bc4(lq[0]) * ld4(r0 + t), a1 = bc4(lq[0]) * ld4(r0 + t + 4);
                    for (Py_ssize_t q = 1; q < J; q++) {
                        const v4 l = bc4(lq[q]);
                        a0 += l * ld4(r0 + q * lbk + t);
                        a1 += l * ld4(r0 + q * lbk + t + 4);
                    }
                    st4(w + t, ld4(w + t) + a0);
                    st4(w + t + 4, ld4(w + t + 4) + a1);
                }
                for (; t + 4 <= rowlen; t += 4) {
                    v4 a0 = bc4(lq[0]) * ld4(r0 + t);
                    for (Py_ssize_t q = 1; q < J; q++)
                        a0 += bc4(lq[q]) * ld4(r0 + q * lbk + t);
                    st4(w + t, ld4(w + t) + a0);
                }
                for (; t < rowlen; t++) {
                    double a0 = lq[0] * r0[t];
                    for (Py_ssize_t q = 1; q < J; q++)
                        a0 += lq[q] * r0[q * lbk + t];
                    w[t] += a0;
                }
            }
        }
    }
}

static void scatter_task(void *p) { dl_scatter((scat_t *)p); }

static PyObject *py_scatter(PyObject *self, PyObject *args) {
    /* scatter(W, shape, L, starts, left, right, U, coef, order, lo, touched, mark, threads) */
    PyObject *oW, *osh, *oL, *ost, *ol, *orr, *oU, *oc, *oor, *olo, *oto, *omk;
    int threads = 1;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOO|i:scatter", &oW, &osh, &oL, &ost, &ol, &orr, &oU,
                          &oc, &oor, &olo, &oto, &omk, &threads))
        return NULL;
    const char *fn = "scatter";
    buf_t B[12] = {{{0}}};
    PyObject *ret = NULL;
    geo_t g = {0};
    scat_t w[2] = {{0}};
    Py_ssize_t J = 0;
    if (box_args(fn, osh, oL, oU, 0, oW, 1, B, &g, &J))
        goto done;
    const Py_ssize_t n = g.n, k = g.k;
    const int64_t *shape = B[0].b.buf, *L = B[1].b.buf;
    Py_ssize_t N = 1;
    for (Py_ssize_t d = 0; d < n; d++)
        N *= shape[d];
    if (get_buf(fn, ost, &B[4], 0, J * n * 8, 8, "starts")
        || get_buf(fn, ol, &B[5], 0, J * g.la * 8, 8, "left")
        || get_buf(fn, orr, &B[6], 0, J * g.lb * 8, 8, "right")
        || get_buf(fn, oc, &B[7], 0, J * 8, 8, "coef")
        || get_buf(fn, oor, &B[8], 0, J * 8, 8, "order")
        || get_buf(fn, olo, &B[9], 0, -1, 8, "lo"))
        goto done;
    Py_ssize_t G = B[9].b.len / 8 - 1;
    if (oto != Py_None && (get_buf(fn, oto, &B[10], 1, N, 1, "touched")
                           || get_buf(fn, omk, &B[11], 0, J, 1, "mark")))
        goto done;
    if (check_groups(fn, B[4].b.buf, shape, L, n, J, B[8].b.buf, B[9].b.buf, G))
        goto done;
    Py_ssize_t gmax = 0;
    const int64_t *lo = B[9].b.buf;
    for (Py_ssize_t i = 0; i < G; i++)
        if (lo[i + 1] - lo[i] > gmax)
            gmax = lo[i + 1] - lo[i];
    int nw = threads >= 2 && G > 1 ? 2 : 1;
    int64_t cut = g.m0;                               /* dimension-0 split of the two workers */
    if (nw == 2) {
        int64_t *load = calloc((size_t)g.m0, sizeof(int64_t)), tot = 0, run = 0, best = -1;
        if (!load) {
            PyErr_NoMemory();
            goto done;
        }
        for (Py_ssize_t i = 0; i < G; i++) {
            const int64_t s0 = ((const int64_t *)B[4].b.buf)[((const int64_t *)B[8].b.buf)[lo[i]] * n];
            for (int64_t d = s0; d < s0 + g.L0; d++) {
                load[d] += lo[i + 1] - lo[i];
                tot += lo[i + 1] - lo[i];
            }
        }
        for (int64_t c = 1; c < g.m0; c++) {          /* the most even split */
            run += load[c - 1];
            int64_t dev = 2 * run - tot < 0 ? tot - 2 * run : 2 * run - tot;
            if (best < 0 || dev < best) {
                best = dev;
                cut = c;
            }
        }
        free(load);
        if (g.m0 < 2)
            nw = 1, cut = g.m0;
    }
    for (int t = 0; t < nw; t++) {
        w[t] = (scat_t){&g, B[3].b.buf, B[10].held ? B[10].b.buf : NULL,
                        B[11].held ? B[11].b.buf : NULL, B[4].b.buf, B[8].b.buf, lo, B[5].b.buf,
                        B[6].b.buf, B[2].b.buf, B[7].b.buf, G,
                        malloc(sizeof(double) * (size_t)(gmax * g.lb * k + 1)),
                        malloc(sizeof(double) * (size_t)(gmax + 1)),
                        malloc(sizeof(double) * (size_t)g.rowlen),
                        malloc(sizeof(Py_ssize_t) * (size_t)(gmax + 1)),
                        t == 0 ? 0 : cut, t == 0 && nw == 2 ? cut : g.m0};
        if (!w[t].ru || !w[t].lq || !w[t].v || !w[t].sel) {
            PyErr_NoMemory();
            goto done;
        }
    }
    run_workers(scatter_task, &w[0], &w[1], nw);
    ret = Py_None;
    Py_INCREF(ret);
done:
    for (int t = 0; t < 2; t++) {
        free(w[t].ru);
        free(w[t].lq);
        free(w[t].v);
        free(w[t].sel);
    }
    geo_free(&g);
    release_all(B, 12);
    return ret;
}

/* ---- read ---------------------------------------------------------------------------- */

typedef struct {
    const geo_t *g;
    const double *W;
    const int64_t *starts, *order, *lo;
    const double *left, *right;
    double *out;                       /* (J, k) */
    Py_ssize_t G;
    double *T;                         /* scratch: (J_g, lb * k) */
    const double **wrow;               /* scratch: (la,) row pointers */
    Py_ssize_t g_lo, g_hi;             /* this worker's groups */
    const double *F;                   /* (J, sum L) packed factors instead of left / right, */
    const int64_t *L;                  /* with the box sizes (NULL: left and right given) */
    double *lr;                        /* scratch (F given): (J_g, la + lb) */
    const double **lrow, **rrow;       /* scratch: (J_g,) the rows of the group */
} read_t;

/* out[0 .. prod L_d) = ((f_d0 (x) f_d0+1) (x) ...), row-major, over the dimensions
 * [d0, d1) of one sample's packed factors f (the products of learning._khatri_rao) */
static void khatri_rao(const double *f, const int64_t *L, Py_ssize_t d0, Py_ssize_t d1,
                       double *out) {
    Py_ssize_t off = 0;
    for (Py_ssize_t d = 0; d < d0; d++)
        off += L[d];
    if (d1 <= d0) {
        out[0] = 1.0;
        return;
    }
    Py_ssize_t len = L[d0];
    memcpy(out, f + off, sizeof(double) * (size_t)len);
    off += L[d0];
    for (Py_ssize_t d = d0 + 1; d < d1; d++) {
        const Py_ssize_t ld = L[d];
        for (Py_ssize_t i = len - 1; i >= 0; i--) {      /* in place, from the back */
            const double v = out[i];
            for (Py_ssize_t j = ld - 1; j >= 0; j--)
                out[i * ld + j] = v * f[off + j];
        }
        len *= ld;
        off += ld;
    }
}

__attribute__((target_clones("arch=x86-64-v3", "default")))
void dl_read(read_t *s) {
    const geo_t *g = s->g;
    const Py_ssize_t k = g->k, la = g->la, lb = g->lb, rowlen = g->rowlen;
    for (Py_ssize_t gi = s->g_lo; gi < s->g_hi; gi++) {
        const Py_ssize_t a = s->lo[gi], J = s->lo[gi + 1] - a;
        const int64_t base = base_of(g, s->starts + s->order[a] * g->n);
        for (Py_ssize_t q = 0; q < J; q++) {           /* the group's left and right rows */
            const int64_t j = s->order[a + q];
            if (s->F) {
                double *l = s->lr + q * (la + lb);
                const double *f = s->F + j * g->sumL;
                khatri_rao(f, s->L, 0, g->h, l);
                khatri_rao(f, s->L, g->h, g->n, l + la);
                s->lrow[q] = l;
                s->rrow[q] = l + la;
            } else {
                s->lrow[q] = s->left + j * la;
                s->rrow[q] = s->right + j * lb;
            }
        }
        /* T_q[ir, o] = sum_il left_q[il] W[il, ir, o], il in order (for each q on its own:
         * blocks of 4 q x 8 t in registers, W loaded once per block) */
        const double **wr = s->wrow;
        for (Py_ssize_t rr = 0; rr < g->rows_r; rr++) {
            for (Py_ssize_t il = 0; il < la; il++)
                wr[il] = s->W + (base + g->off_l[il] + g->off_r[rr]) * k;
            if (rr == 0)                               /* this group's first rows */
                for (Py_ssize_t il = 0; il < la && il < 8; il++)
                    prefetch_row(wr[il], rowlen, 0);
            /* the rows of the next rr (or the next group's first rows), one per il below */
            const int64_t nbase = rr + 1 < g->rows_r ? base
                : (gi + 1 < s->g_hi ? base_of(g, s->starts + s->order[s->lo[gi + 1]] * g->n) : -1);
            const int64_t nr = rr + 1 < g->rows_r ? g->off_r[rr + 1] : 0;
            if (J == 1 && rowlen >= 8) {
                /* one sample (the estimator's per-sample call): four of its blocks of 8 at
                 * a time instead of one block for four samples, the same sums (each
                 * element's over il in order, a partial last block taken as the 8 at the
                 * row's end), so the same numbers as in a group */
                const double *l0 = s->lrow[0];
                double *T0 = s->T + rr * rowlen;
                for (Py_ssize_t t0 = 0; t0 < rowlen; t0 += 32) {
                    Py_ssize_t tb[4];
                    int nb = 0;
                    for (; nb < 4 && t0 + 8 * nb < rowlen; nb++)
                        tb[nb] = t0 + 8 * nb + 8 > rowlen ? rowlen - 8 : t0 + 8 * nb;
                    for (int b = nb; b < 4; b++)
                        tb[b] = tb[nb - 1];
                    v4 c[8] = {0};
                    const int pf = t0 == 0 && nbase >= 0;
                    for (Py_ssize_t il = 0; il < la; il++) {
                        if (pf)
                            prefetch_row(s->W + (nbase + g->off_l[il] + nr) * k, rowlen, 0);
                        const v4 l = bc4(l0[il]);
                        const double *w = wr[il];
                        for (int b = 0; b < 4; b++) {
                            c[2 * b] += l * ld4(w + tb[b]);
                            c[2 * b + 1] += l * ld4(w + tb[b] + 4);
                        }
                    }
                    for (int b = nb - 1; b >= 0; b--) {
                        st4(T0 + tb[b], c[2 * b]);
                        st4(T0 + tb[b] + 4, c[2 * b + 1]);
                    }
                }
                continue;
            }
            for (Py_ssize_t q0 = 0; q0 < J; q0 += 4) {
                const Py_ssize_t nq = J - q0 < 4 ? J - q0 : 4;
                const double *lp[4];
                for (Py_ssize_t i = 0; i < 4; i++)        /* a short block repeats its last */
                    lp[i] = s->lrow[q0 + (i < nq ? i : nq - 1)];
                double *Tq[4];
                for (Py_ssize_t i = 0; i < 4; i++)
                    Tq[i] = s->T + (q0 + (i < nq ? i : nq - 1)) * lb * k + rr * rowlen;
                Py_ssize_t t = 0;
                /* blocks of 8; a last partial one is taken as the 8 at the row's end: it
                 * overlaps the block before and stores the same sums again (each element's
                 * sum runs over il in the same order in every block), at the throughput
                 * of 8 independent sums instead of the latency of 1-4 */
                for (; t < rowlen && rowlen >= 8; t += 8) {
                    if (t + 8 > rowlen)
                        t = rowlen - 8;
                    v4 c[8] = {0};
                    const int pf = q0 == 0 && t == 0 && nbase >= 0;
                    for (Py_ssize_t il = 0; il < la; il++) {
                        if (pf)
                            prefetch_row(s->W + (nbase + g->off_l[il] + nr) * k, rowlen, 0);
                        const v4 w0 = ld4(wr[il] + t), w1 = ld4(wr[il] + t + 4);
                        for (int i = 0; i < 4; i++) {
                            const v4 l = bc4(lp[i][il]);
                            c[2 * i] += l * w0;
                            c[2 * i + 1] += l * w1;
                        }
                    }
                    for (Py_ssize_t i = nq - 1; i >= 0; i--) {
                        st4(Tq[i] + t, c[2 * i]);
                        st4(Tq[i] + t + 4, c[2 * i + 1]);
                    }
                }
                for (; t + 4 <= rowlen; t += 4) {
                    v4 c[4] = {0};
                    for (Py_ssize_t il = 0; il < la; il++) {
                        const v4 w0 = ld4(wr[il] + t);
                        for (int i = 0; i < 4; i++)
                            c[i] += bc4(lp[i][il]) * w0;
                    }
                    for (Py_ssize_t i = nq - 1; i >= 0; i--)
                        st4(Tq[i] + t, c[i]);
                }
                for (; t < rowlen; t++) {
                    double c[4] = {0};
                    for (Py_ssize_t il = 0; il < la; il++) {
                        const double w0 = wr[il][t];
                        for (int i = 0; i < 4; i++)
                            c[i] += lp[i][il] * w0;
                    }
                    for (Py_ssize_t i = nq - 1; i >= 0; i--)
                        Tq[i][t] = c[i];
                }
            }
        }
        /* out_q[o] = sum_ir right_q[ir] T_q[ir, o], ir in order */
        for (Py_ssize_t q = 0; q < J; q++) {
            const int64_t j = s->order[a + q];
            const double *r = s->rrow[q], *T = s->T + q * lb * k;
            double *out = s->out + j * k;
            for (Py_ssize_t o = 0; o < k; o++)
                out[o] = 0.0;
            for (Py_ssize_t ir = 0; ir < lb; ir++)
                for (Py_ssize_t o = 0; o < k; o++)
                    out[o] += r[ir] * T[ir * k + o];
        }
    }
}

static void read_task(void *p) { dl_read((read_t *)p); }

static PyObject *read_impl(PyObject *args, int factors) {
    /* read(W, shape, L, starts, left, right, order, lo, out, threads)
     * read_f(W, shape, L, starts, F, order, lo, out, threads) */
    PyObject *oW, *osh, *oL, *ost, *ol = NULL, *orr = NULL, *oor, *olo, *oout;
    int threads = 1;
    if (factors) {
        if (!PyArg_ParseTuple(args, "OOOOOOOO|i:read_f", &oW, &osh, &oL, &ost, &ol, &oor, &olo,
                              &oout, &threads))
            return NULL;
    } else if (!PyArg_ParseTuple(args, "OOOOOOOOO|i:read", &oW, &osh, &oL, &ost, &ol, &orr,
                                 &oor, &olo, &oout, &threads))
        return NULL;
    const char *fn = factors ? "read_f" : "read";
    buf_t B[9] = {{{0}}};
    PyObject *ret = NULL;
    geo_t g = {0};
    read_t w[2] = {{0}};
    Py_ssize_t J = 0;
    if (box_args(fn, osh, oL, oout, 1, oW, 0, B, &g, &J))
        goto done;
    const Py_ssize_t n = g.n, k = g.k;
    const int64_t *shape = B[0].b.buf, *L = B[1].b.buf;
    if (get_buf(fn, ost, &B[4], 0, J * n * 8, 8, "starts")
        || (factors ? get_buf(fn, ol, &B[5], 0, J * g.sumL * 8, 8, "F")
                    : (get_buf(fn, ol, &B[5], 0, J * g.la * 8, 8, "left")
                       || get_buf(fn, orr, &B[6], 0, J * g.lb * 8, 8, "right")))
        || get_buf(fn, oor, &B[7], 0, J * 8, 8, "order")
        || get_buf(fn, olo, &B[8], 0, -1, 8, "lo"))
        goto done;
    Py_ssize_t G = B[8].b.len / 8 - 1;
    if (check_groups(fn, B[4].b.buf, shape, L, n, J, B[7].b.buf, B[8].b.buf, G))
        goto done;
    Py_ssize_t gmax = 0;
    const int64_t *lo = B[8].b.buf;
    for (Py_ssize_t i = 0; i < G; i++)
        if (lo[i + 1] - lo[i] > gmax)
            gmax = lo[i + 1] - lo[i];
    int nw = threads >= 2 && G > 1 ? 2 : 1;
    Py_ssize_t gcut = G;                              /* the groups of worker 0: half the rows */
    if (nw == 2)
        for (gcut = 1; gcut < G - 1 && 2 * lo[gcut] < J; gcut++)
            ;
    for (int t = 0; t < nw; t++) {
        w[t] = (read_t){&g, B[3].b.buf, B[4].b.buf, B[7].b.buf, lo,
                        factors ? NULL : B[5].b.buf, factors ? NULL : B[6].b.buf,
                        B[2].b.buf, G, malloc(sizeof(double) * (size_t)(gmax * g.lb * k + 1)),
                        malloc(sizeof(double *) * (size_t)g.la), t == 0 ? 0 : gcut,
                        t == 0 ? gcut : G, factors ? B[5].b.buf : NULL, L,
                        factors ? malloc(sizeof(double) * (size_t)(gmax * (g.la + g.lb) + 1))
                                : NULL,
                        malloc(sizeof(double *) * (size_t)(gmax + 1)),
                        malloc(sizeof(double *) * (size_t)(gmax + 1))};
        if (!w[t].T || !w[t].wrow || (factors && !w[t].lr) || !w[t].lrow || !w[t].rrow) {
            PyErr_NoMemory();
            goto done;
        }
    }
    run_workers(read_task, &w[0], &w[1], nw);
    ret = Py_None;
    Py_INCREF(ret);
done:
    for (int t = 0; t < 2; t++) {
        free(w[t].T);
        free((void *)w[t].wrow);
        free(w[t].lr);
        free((void *)w[t].lrow);
        free((void *)w[t].rrow);
    }
    geo_free(&g);
    release_all(B, 9);
    return ret;
}

static PyObject *py_read(PyObject *self, PyObject *args) { return read_impl(args, 0); }

static PyObject *py_read_f(PyObject *self, PyObject *args) { return read_impl(args, 1); }

/* ---- solve_k: the same system with the kernel computed in the loop ------------------ */

/* The chunk's Eqs. 3-4 as one unit lower-triangular system (learning._chunk), by
 * plain forward substitution, row by row:
 *   D[i] = q3[i] (rc[i] + G[i, 0] u0 + tl (x) sum_{p < i} G[i, p+1] bq[p+1] D[p])
 *   e[i] = 0 if reset[i] else a e[i-1] + D[i]      (e[-1] = e_before)
 * with G[i, p+1] = S_loc(x[c0+i]) . S_loc(x[c0+p]) (G[i, 0] with x[c0-1]; 0 when c0 = 0)
 * formed here from the 1-D factors:
 * G = prod_d sum_t f_{k,d}(t) E_d[s_{k,d} + t, col], E_d (m_d, W) the factors
 * of the chunk's samples (column c: sample c0-1+c) placed at their box indices, zero
 * elsewhere.  Four columns at a time; the update terms enter as DTb[o, col] =
 * bq[col] D[col-1, o], zero until row col-1 is solved, so the columns past the row add
 * exact zeros.  Every entry is computed alone (no BLAS): the numbers of a row do not depend
 * on the chunk's length. */
typedef struct {
    Py_ssize_t n, cn, W, c0;
    const int64_t *starts, *L;
    const double *F;                   /* (K, sumL) packed factors */
    Py_ssize_t sumL;
    const double *rc, *u0, *bq, *q3, *tl, *e_before;
    const uint8_t *reset;
    double a;
    double *D, *Ez;
    double *E[MAX_DIM];                /* (m_d, W) each */
    double *DTb;                       /* (n, W) */
    int32_t *qlo, *qhi;                /* (W / 4, n): box starts' range over columns 4q+1.. */
} solvek_t;

/* One row's view of the chunk: its factors, the rows s_{k,d} of every E_d, the overlap
 * window of its box starts (lo < start < hi), its sums over the columns so far. */
typedef struct {
    const double *f;
    const double *E0[MAX_DIM];
    int32_t lo[MAX_DIM], hi[MAX_DIM];
    v4 acc[MAX_DIM];
} krow_t;

/* acc += G[row, col .. col+3] DTb[:, col .. col+3] over the column blocks [c_lo, c_hi] (col
 * = 1 mod 4); a block whose box starts lie, in some dimension, L_d or more from the row's
 * (no overlap: zero entries, ~half the blocks along a trajectory) is skipped before
 * anything is loaded.  FIVE: 5 dimensions with boxes of 5 (the default lattice), the loops
 * written out; else n and the box sizes from s.  The product over the dimensions runs
 * d = 0, 1, ... */
static inline __attribute__((always_inline)) void krow_cols(const solvek_t *s, krow_t *r,
                                                              Py_ssize_t c_lo, Py_ssize_t c_hi,
                                                              const int FIVE) {
    const Py_ssize_t n = FIVE ? 5 : s->n, W = s->W;
    for (Py_ssize_t col = c_lo; col <= c_hi; col += 4) {
        const Py_ssize_t q = (col - 1) / 4;
        const int32_t *ql = s->qlo + q * n, *qh = s->qhi + q * n;
        int apart = 0;
        for (Py_ssize_t d = 0; d < n; d++)
            apart |= (qh[d] <= r->lo[d]) | (ql[d] >= r->hi[d]);
        if (apart)
            continue;
        v4 kv;
        if (FIVE) {
            const double *f = r->f;
#define DOT5(d) (bc4(f[5 * d]) * ld4(r->E0[d] + col) + bc4(f[5 * d + 1]) * ld4(r->E0[d] + W + col) \
                 + bc4(f[5 * d + 2]) * ld4(r->E0[d] + 2 * W + col)                                  \
                 + bc4(f[5 * d + 3]) * ld4(r->E0[d] + 3 * W + col)                                  \
                 + bc4(f[5 * d + 4]) * ld4(r->E0[d] + 4 * W + col))
            kv = DOT5(0) * DOT5(1);
            kv *= DOT5(2);
            kv *= DOT5(3);
            kv *= DOT5(4);
#undef DOT5
        } else {
            Py_ssize_t off = 0;
            kv = bc4(1.0);
            for (Py_ssize_t d = 0; d < n; d++) {
                const double *e0 = r->E0[d] + col;
                v4 dv = bc4(r->f[off]) * ld4(e0);
                for (Py_ssize_t t = 1; t < s->L[d]; t++)
                    dv += bc4(r->f[off + t]) * ld4(e0 + t * W);
                off += s->L[d];
                kv = d == 0 ? dv : kv * dv;
            }
        }
        for (Py_ssize_t o = 0; o < n; o++)
            r->acc[o] += kv * ld4(s->DTb + o * W + col);
    }
}

#define KROWS 16       /* rows of a block (a multiple of 4) */
#define KCOLS 32       /* columns of a block of the known part (a multiple of 4) */

/* The rows in blocks of KROWS: the columns before the block (their D known) for all its
 * rows, KCOLS columns at a time (the E_d columns of a block stay in L1 across its rows),
 * then each row's columns within the block and its D, in order. */
static inline __attribute__((always_inline)) void solve_k_rows(solvek_t *s, const int FIVE) {
    const Py_ssize_t n = FIVE ? 5 : s->n, W = s->W, sumL = s->sumL;
    double e[MAX_DIM];
    for (Py_ssize_t o = 0; o < n; o++)
        e[o] = s->e_before[o];
    krow_t rows[KROWS];
    for (Py_ssize_t r0 = 0; r0 < s->cn; r0 += KROWS) {
        const Py_ssize_t r1 = r0 + KROWS < s->cn ? r0 + KROWS : s->cn;
        for (Py_ssize_t i = r0; i < r1; i++) {
            krow_t *r = &rows[i - r0];
            const Py_ssize_t k = s->c0 + i;
            const int64_t *sk = s->starts + k * n;
            r->f = s->F + k * sumL;
            for (Py_ssize_t d = 0; d < n; d++) {
                const Py_ssize_t Ld = FIVE ? 5 : s->L[d];
                r->E0[d] = s->E[d] + sk[d] * W;
                r->lo[d] = (int32_t)(sk[d] - Ld);
                r->hi[d] = (int32_t)(sk[d] + Ld);
                r->acc[d] = bc4(0.0);
            }
        }
        for (Py_ssize_t cb = 1; cb <= r0; cb += KCOLS) {   /* columns 1 .. r0: D known */
            const Py_ssize_t ce = cb + KCOLS - 4 < r0 - 3 ? cb + KCOLS - 4 : r0 - 3;
            for (Py_ssize_t i = r0; i < r1; i++)
                krow_cols(s, &rows[i - r0], cb, ce, FIVE);
        }
        for (Py_ssize_t i = r0; i < r1; i++) {
            krow_t *r = &rows[i - r0];
            krow_cols(s, r, r0 + 1, i, FIVE);              /* zeros past column i */
            double g0 = 0.0;                               /* G(k, c0 - 1): column 0 */
            if (s->c0 > 0) {
                Py_ssize_t off = 0;
                for (Py_ssize_t d = 0; d < n; d++) {
                    const Py_ssize_t Ld = FIVE ? 5 : s->L[d];
                    double dv = 0.0;
                    for (Py_ssize_t t = 0; t < Ld; t++)
                        dv += r->f[off + t] * r->E0[d][t * W];
                    off += Ld;
                    g0 = d == 0 ? dv : g0 * dv;
                }
            }
            double *d = s->D + i * n, *ez = s->Ez + i * n;
            const double *rc = s->rc + i * n;
            for (Py_ssize_t o = 0; o < n; o++) {
                const v4 a4 = r->acc[o];
                const double sum = (a4[0] + a4[1]) + (a4[2] + a4[3]);
                d[o] = s->q3[i] * ((rc[o] + g0 * s->u0[o]) + s->tl[o] * sum);
                e[o] = s->reset[i] ? 0.0 : s->a * e[o] + d[o];
                ez[o] = e[o];
                if (i + 1 < s->cn)
                    s->DTb[o * W + i + 1] = s->bq[i + 1] * d[o];
            }
        }
    }
}

__attribute__((target_clones("arch=x86-64-v3", "default")))
void dl_solve_k(solvek_t *s) {
    int uniform5 = s->n == 5;
    for (Py_ssize_t d = 0; d < s->n; d++)
        uniform5 &= s->L[d] == 5;
    if (uniform5)                  /* the default lattice: 5 dimensions, boxes of 5 */
        solve_k_rows(s, 1);
    else
        solve_k_rows(s, 0);
}

static PyObject *py_solve_k(PyObject *self, PyObject *args) {
    /* solve_k(shape, L, starts, F, c0, cn, rc, u0, bq, q3, tl, reset, a, e_before, D, Ez) */
    PyObject *osh, *oL, *ost, *oF, *orc, *ou0, *obq, *oq3, *otl, *ors, *oeb, *oD, *oEz;
    Py_ssize_t c0, cn;
    double a;
    if (!PyArg_ParseTuple(args, "OOOOnnOOOOOOdOOO:solve_k", &osh, &oL, &ost, &oF, &c0, &cn,
                          &orc, &ou0, &obq, &oq3, &otl, &ors, &a, &oeb, &oD, &oEz))
        return NULL;
    const char *fn = "solve_k";
    buf_t B[13] = {{{0}}};
    PyObject *ret = NULL;
    solvek_t s = {0};
    if (get_buf(fn, osh, &B[0], 0, -1, 8, "shape"))
        goto done;
    const Py_ssize_t n = B[0].b.len / 8;
    if (n < 1 || n > MAX_DIM) {
        PyErr_Format(PyExc_ValueError, "_dlcore.solve_k: need 1 <= n <= %d, got %zd", MAX_DIM,
                     n);
        goto done;
    }
    if (get_buf(fn, oL, &B[1], 0, n * 8, 8, "L"))
        goto done;
    const int64_t *shape = B[0].b.buf, *L = B[1].b.buf;
    Py_ssize_t sumL = 0;
    for (Py_ssize_t d = 0; d < n; d++) {
        if (L[d] < 1 ||  shape[d] < L[d]) {
            PyErr_Format(PyExc_ValueError, "_dlcore.solve_k: a box of %lld nodes does not "
                         "fit the %lld nodes of dimension %zd", (long long)L[d],
                         (long long)shape[d], d);
            goto done;
        }
        sumL += L[d];
    }
    if (get_buf(fn, ost, &B[2], 0, -1, 8, "starts"))
        goto done;
    const Py_ssize_t K = B[2].b.len / 8 / n;
    if (K * n * 8 != B[2].b.len) {
        PyErr_Format(PyExc_ValueError, "_dlcore.solve_k: starts must be (K, %zd)", n);
        goto done;
    }
    if (c0 < 0 || cn < 0 || c0 + cn > K) {
        PyErr_Format(PyExc_ValueError, "_dlcore.solve_k: rows %zd..%zd are outside the %zd "
                     "samples", c0, c0 + cn - 1, K);
        goto done;
    }
    if (get_buf(fn, oF, &B[3], 0, K * sumL * 8, 8, "F")
        || get_buf(fn, orc, &B[4], 0, cn * n * 8, 8, "rc")
        || get_buf(fn, ou0, &B[5], 0, n * 8, 8, "u0")
        || get_buf(fn, obq, &B[6], 0, cn * 8, 8, "bq")
        || get_buf(fn, oq3, &B[7], 0, cn * 8, 8, "q3")
        || get_buf(fn, otl, &B[8], 0, n * 8, 8, "tl")
        || get_buf(fn, ors, &B[9], 0, cn, 1, "reset")
        || get_buf(fn, oeb, &B[10], 0, n * 8, 8, "e_before")
        || get_buf(fn, oD, &B[11], 1, cn * n * 8, 8, "D")
        || get_buf(fn, oEz, &B[12], 1, cn * n * 8, 8, "Ez"))
        goto done;
    const int64_t *st = B[2].b.buf;
    for (Py_ssize_t k = c0 > 0 ? c0 - 1 : 0; k < c0 + cn; k++)
        for (Py_ssize_t d = 0; d < n; d++)
            if (st[k * n + d] < 0 || st[k * n + d] > shape[d] - L[d]) {
                PyErr_Format(PyExc_ValueError, "_dlcore.solve_k: the box of row %zd starts at "
                             "%lld in dimension %zd, outside 0..%lld", k,
                             (long long)st[k * n + d], d, (long long)(shape[d] - L[d]));
                goto done;
            }
    const Py_ssize_t W = ((cn + 1 + 3) / 4) * 4 + 4;    /* columns, padded for 4-wide loads */
    const double *F = B[3].b.buf;
    s = (solvek_t){n, cn, W, c0, st, L, F, sumL, B[4].b.buf, B[5].b.buf, B[6].b.buf,
                   B[7].b.buf, B[8].b.buf, B[10].b.buf, B[9].b.buf, a, B[11].b.buf,
                   B[12].b.buf, {0}, NULL};
    s.DTb = calloc((size_t)(n * W), sizeof(double));
    s.qlo = malloc(sizeof(int32_t) * (size_t)(W / 4 * n));
    s.qhi = malloc(sizeof(int32_t) * (size_t)(W / 4 * n));
    if (!s.DTb || !s.qlo || !s.qhi) {
        PyErr_NoMemory();
        goto done;
    }
    for (Py_ssize_t d = 0; d < n; d++) {
        s.E[d] = calloc((size_t)(shape[d] * W), sizeof(double));
        if (!s.E[d]) {
            PyErr_NoMemory();
            goto done;
        }
    }
    {
        Py_ssize_t off = 0;
        for (Py_ssize_t d = 0; d < n; d++) {
            for (Py_ssize_t c = 0; c <= cn; c++) {     /* column c: sample c0 - 1 + c */
                const Py_ssize_t k = c0 - 1 + c;
                if (k < 0 || k >= K)
                    continue;
                for (Py_ssize_t t = 0; t < L[d]; t++)
                    s.E[d][(st[k * n + d] + t) * W + c] = F[k * sumL + off + t];
            }
            off += L[d];
        }
        for (Py_ssize_t q = 0; q < W / 4; q++)         /* columns 4q+1 .. 4q+4 */
            for (Py_ssize_t d = 0; d < n; d++) {
                int32_t mn = INT32_MAX, mx = INT32_MIN;
                for (Py_ssize_t c = 4 * q + 1; c <= 4 * q + 4 && c <= cn; c++) {
                    const Py_ssize_t k = c0 - 1 + c;
                    if (k < 0 || k >= K)
                        continue;
                    const int32_t v = (int32_t)st[k * n + d];
                    mn = v < mn ? v : mn;
                    mx = v > mx ? v : mx;
                }
                s.qlo[q * n + d] = mn;                 /* no sample: never overlaps */
                s.qhi[q * n + d] = mn == INT32_MAX ? INT32_MIN : mx;
            }
    }
    Py_BEGIN_ALLOW_THREADS
    dl_solve_k(&s);
    Py_END_ALLOW_THREADS
    ret = Py_None;
    Py_INCREF(ret);
done:
    free(s.DTb);
    free(s.qlo);
    free(s.qhi);
    for (Py_ssize_t d = 0; d < MAX_DIM; d++)
        free(s.E[d]);
    release_all(B, 13);
    return ret;
}

/* ---- excitation ---------------------------------------------------------------------- */

/* exc[i] = max(exc[i], s_i(x_k)) over the core of each sample's box: the nodes within rc_d of
 * the nearest node, clipped to the box.  s_i = ((f_0 f_1) f_2) ... in that order (the
 * products of Lattice.outer, bit for bit), so the maxima are exact. */
typedef struct {
    double *exc;
    const int64_t *shape, *L, *rc, *starts, *nearest;
    const double **F;
    const int64_t *order;             /* the samples in this order (cache: equal cores together) */
    Py_ssize_t K, n;
} exc_t;

static void dl_excitation(exc_t *s) {
    const Py_ssize_t n = s->n;
    int64_t stride[MAX_DIM], lo[MAX_DIM], hi[MAX_DIM], j[MAX_DIM];
    double pre[MAX_DIM + 1];
    int64_t acc = 1;
    for (Py_ssize_t d = n - 1; d >= 0; d--) {
        stride[d] = acc;
        acc *= s->shape[d];
    }
    for (Py_ssize_t kk = 0; kk < s->K; kk++) {
        const int64_t k = s->order[kk];
        const int64_t *st = s->starts + k * n, *nr = s->nearest + k * n;
        int empty = 0;
        for (Py_ssize_t d = 0; d < n; d++) {
            lo[d] = nr[d] - s->rc[d] > st[d] ? nr[d] - s->rc[d] : st[d];
            hi[d] = nr[d] + s->rc[d] + 1 < st[d] + s->L[d] ? nr[d] + s->rc[d] + 1
                                                              : st[d] + s->L[d];
            if (hi[d] <= lo[d])
                empty = 1;
            j[d] = lo[d];
        }
        if (empty)
            continue;
        /* the first n - 1 dimensions by an odometer (pre[d + 1] = f_0 ... f_d, multiplied
         * left to right), the last one as the inner loop */
        const Py_ssize_t last = n - 1;
        const double *fl = s->F[last] + k * s->L[last] - st[last];
        Py_ssize_t from = 0;
        for (;;) {
            int64_t node = 0;
            for (Py_ssize_t d = from; d < last; d++) {
                const double f = s->F[d][k * s->L[d] + (j[d] - st[d])];
                pre[d + 1] = d == 0 ? f : pre[d] * f;
            }
            for (Py_ssize_t d = 0; d < last; d++)
                node += j[d] * stride[d];
            double *e = s->exc + node;
            if (last == 0) {
                for (int64_t jl = lo[0]; jl < hi[0]; jl++)
                    if (fl[jl] > e[jl])
                        e[jl] = fl[jl];
            } else {
                const double p = pre[last];
                for (int64_t jl = lo[last]; jl < hi[last]; jl++) {
                    const double v = p * fl[jl];
                    if (v > e[jl])
                        e[jl] = v;
                }
            }
            Py_ssize_t d = last - 1;    /* odometer: the later dimensions faster */
            while (d >= 0 && ++j[d] >= hi[d]) {
                j[d] = lo[d];
                d--;
            }
            if (d < 0)
                break;
            from = d;
        }
    }
}

static PyObject *py_excitation(PyObject *self, PyObject *args) {
    /* excitation(exc, shape, L, rc, starts, nearest, F, order) with F a list of n (K, L_d)
     * arrays and order a permutation of 0..K-1 */
    PyObject *oexc, *osh, *oL, *orc, *ost, *onr, *oF, *oord;
    if (!PyArg_ParseTuple(args, "OOOOOOOO:excitation", &oexc, &osh, &oL, &orc, &ost, &onr, &oF,
                          &oord))
        return NULL;
    const char *fn = "excitation";
    buf_t B[7] = {{{0}}}, FB[MAX_DIM] = {{{0}}};
    const double *Fp[MAX_DIM];
    PyObject *ret = NULL, *seq = PySequence_Fast(oF, "_dlcore.excitation: F must be a list");
    if (!seq)
        return NULL;
    if (get_buf(fn, osh, &B[0], 0, -1, 8, "shape"))
        goto done;
    Py_ssize_t n = B[0].b.len / 8;
    if (n < 1 || n > MAX_DIM || PySequence_Fast_GET_SIZE(seq) != n) {
        PyErr_Format(PyExc_ValueError, "_dlcore.excitation: need 1 <= n <= %d and n factor "
                     "arrays, got n=%zd and %zd", MAX_DIM, n, PySequence_Fast_GET_SIZE(seq));
        goto done;
    }
    if (get_buf(fn, oL, &B[1], 0, n * 8, 8, "L") || get_buf(fn, orc, &B[2], 0, n * 8, 8, "rc")
        || get_buf(fn, ost, &B[3], 0, -1, 8, "starts"))
        goto done;
    const int64_t *shape = B[0].b.buf, *L = B[1].b.buf, *rc = B[2].b.buf;
    Py_ssize_t K = B[3].b.len / (8 * n), N = 1;
    for (Py_ssize_t d = 0; d < n; d++) {
        if (L[d] < 1 || shape[d] < L[d] || rc[d] < 0) {
            PyErr_Format(PyExc_ValueError, "_dlcore.excitation: bad box, lattice or radius in "
                         "dimension %zd", d);
            goto done;
        }
        N *= shape[d];
    }
    if (B[3].b.len != K * n * 8 || get_buf(fn, onr, &B[4], 0, K * n * 8, 8, "nearest")
        || get_buf(fn, oexc, &B[5], 1, N * 8, 8, "exc")) {
        if (!PyErr_Occurred())
            PyErr_SetString(PyExc_ValueError, "_dlcore.excitation: starts is not (K, n)");
        goto done;
    }
    for (Py_ssize_t d = 0; d < n; d++) {
        if (get_buf(fn, PySequence_Fast_GET_ITEM(seq, d), &FB[d], 0, K * L[d] * 8, 8, "F[d]"))
            goto done;
        Fp[d] = FB[d].b.buf;
    }
    if (get_buf(fn, oord, &B[6], 0, K * 8, 8, "order"))
        goto done;
    const int64_t *st = B[3].b.buf, *nr = B[4].b.buf, *ord = B[6].b.buf;
    for (Py_ssize_t i = 0; i < K; i++)
        if (ord[i] < 0 || ord[i] >= K) {
            PyErr_Format(PyExc_ValueError, "_dlcore.excitation: order[%zd] = %lld is outside "
                         "0..%zd", i, (long long)ord[i], K - 1);
            goto done;
        }
    for (Py_ssize_t i = 0; i < K * n; i++) {
        Py_ssize_t d = i % n;
        if (st[i] < 0 || st[i] > shape[d] - L[d] || nr[i] < 0 || nr[i] >= shape[d]) {
            PyErr_Format(PyExc_ValueError, "_dlcore.excitation: row %zd: box start %lld or "
                         "nearest node %lld outside the lattice in dimension %zd", i / n,
                         (long long)st[i], (long long)nr[i], d);
            goto done;
        }
    }
    exc_t s = {B[5].b.buf, shape, L, rc, st, nr, Fp, ord, K, n};
    Py_BEGIN_ALLOW_THREADS
    dl_excitation(&s);
    Py_END_ALLOW_THREADS
    ret = Py_None;
    Py_INCREF(ret);
done:
    release_all(B, 7);
    release_all(FB, MAX_DIM);
    Py_DECREF(seq);
    return ret;
}

static PyMethodDef methods[] = {
    {"scatter", py_scatter, METH_VARARGS,
     "scatter(W, shape, L, starts, left, right, U, coef, order, lo, touched, mark): "
     "W[box] += sum coef_j S_loc_j (x) U_j per group of rows on one box (see learning.py); "
     "touched (or None) set on the boxes of groups with a mark."},
    {"solve_k", py_solve_k, METH_VARARGS,
     "solve_k(shape, L, starts, F, c0, cn, rc, u0, bq, q3, tl, reset, a, e_before, D, Ez): "
     "solve with the kernel formed from the packed factors F (K, sum L) in the loop."},
    {"excitation", py_excitation, METH_VARARGS,
     "excitation(exc, shape, L, rc, starts, nearest, F): exc = max(exc, s_i(x_k)) over the "
     "core of each sample's box (see native.excitation)."},
    {"read_f", py_read_f, METH_VARARGS,
     "read_f(W, shape, L, starts, F, order, lo, out, threads=1): read with the left and right "
     "products formed here from the packed factors F (J, sum L)."},
    {"read", py_read, METH_VARARGS,
     "read(W, shape, L, starts, left, right, order, lo, out): out_j = W[box_j]^T S_loc_j."},
    {NULL, NULL, 0, NULL}};

static struct PyModuleDef module = {PyModuleDef_HEAD_INIT, "_dlcore",
                                    "The box loops of the learning and of Eq. 6 in C (native.py).", -1,
                                    methods};

PyMODINIT_FUNC PyInit__dlcore(void) { return PyModule_Create(&module); }
