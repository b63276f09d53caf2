/* LTMOA* label setting in C, for the numpy-free path of `mopp pareto` (services/planner/search/native.py).
 *
 * The same search as the plain-Python reference (reference.py, `search_python` in its default mode): labels
 * popped in lexicographic order of f = g + h (ties: the order they were made), h the per-objective Dijkstra
 * distances to the goal; lazy checks at extraction and cheap ones at generation against the truncated
 * vectors (objectives 2..k) of the labels expanded at a node and of the solutions; the arc back to a
 * label's parent node skipped. One solution per efficient cost vector. Sums are plain double additions in
 * the reference's order (no -ffast-math, no contraction: there is no multiply to fuse), so costs are the
 * same bits.
 *
 * Built at first use with the system C compiler into the user's cache and loaded with ctypes (native.py),
 * so a one-shot command needs neither numpy nor numba. Every allocation is checked; on failure the search
 * returns -1 and the caller falls back to the other kernels.
 */
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

typedef struct {
    double *v;   /* len vectors of `dim` doubles */
    int64_t len, cap;
} Front;

typedef struct {
    int k;
    int64_t nsol, solcap;
    double *sol_costs;   /* nsol * k */
    int64_t *sol_off;    /* nsol + 1 offsets into sol_nodes */
    int32_t *sol_nodes;
    int64_t nodes_len, nodes_cap;
    int64_t expanded;
} Result;

static int grow(void **p, int64_t *cap, int64_t need, size_t item) {
    if (need <= *cap) return 0;
    int64_t c = *cap ? *cap : 16;
    while (c < need) c *= 2;
    void *q = realloc(*p, (size_t)c * item);
    if (!q) return -1;
    *p = q;
    *cap = c;
    return 0;
}

/* Two dimensions (three objectives, the common case) keep the front as a staircase: sorted by the first
 * component, strictly increasing, the second then strictly decreasing (no vector of it weakly dominates
 * another). The vectors are the same as the linear front's (same set, same answers); a check is a binary
 * search instead of a scan: among the vectors whose first component is <= x0 (a prefix), the last has the
 * smallest second component. */
static int64_t upper_bound0(const Front *f, double x0) {  /* the first vector with t0 > x0 */
    int64_t lo = 0, hi = f->len;
    while (lo < hi) {
        int64_t mid = lo + (hi - lo) / 2;
        if (f->v[2 * mid] <= x0) lo = mid + 1; else hi = mid;
    }
    return lo;
}

static int dominated2(const Front *f, const double *x) {
    int64_t i = upper_bound0(f, x[0]);
    return i > 0 && f->v[2 * (i - 1) + 1] <= x[1];
}

/* x is not weakly dominated by the front (the caller checked): the vectors it weakly dominates are the
 * ones from the first with t0 >= x0 while t1 >= x1, a contiguous run; x takes their place */
static int add_front2(Front *f, const double *x) {
    int64_t lo = 0, hi = f->len;
    while (lo < hi) {  /* the first vector with t0 >= x0 */
        int64_t mid = lo + (hi - lo) / 2;
        if (f->v[2 * mid] < x[0]) lo = mid + 1; else hi = mid;
    }
    int64_t end = lo;
    while (end < f->len && f->v[2 * end + 1] >= x[1]) end++;
    int64_t len = f->len - (end - lo) + 1;
    if (grow((void **)&f->v, &f->cap, len, sizeof(double) * 2)) return -1;
    memmove(f->v + 2 * (lo + 1), f->v + 2 * end, sizeof(double) * 2 * (size_t)(f->len - end));
    f->v[2 * lo] = x[0];
    f->v[2 * lo + 1] = x[1];
    f->len = len;
    return 0;
}

/* some vector of the front is <= x in every one of `dim` components (dim 0: the front is not empty) */
static int dominated(const Front *f, const double *x, int dim) {
    if (dim == 2) return dominated2(f, x);
    for (int64_t j = 0; j < f->len; j++) {
        const double *t = f->v + j * dim;
        int c = 0;
        while (c < dim && t[c] <= x[c]) c++;
        if (c == dim) return 1;
    }
    return 0;
}

/* drop the vectors x weakly dominates, then append x (x is not weakly dominated by the front) */
static int add_front(Front *f, const double *x, int dim) {
    if (dim == 2) return add_front2(f, x);
    int64_t kept = 0;
    for (int64_t j = 0; j < f->len; j++) {
        const double *t = f->v + j * dim;
        int c = 0;
        while (c < dim && x[c] <= t[c]) c++;
        if (c == dim) continue;
        if (kept != j) memmove(f->v + kept * dim, t, sizeof(double) * (size_t)dim);
        kept++;
    }
    f->len = kept;
    if (dim > 0 && grow((void **)&f->v, &f->cap, f->len + 1, sizeof(double) * (size_t)dim)) return -1;
    if (dim > 0) memcpy(f->v + f->len * dim, x, sizeof(double) * (size_t)dim);
    f->len++;
    return 0;
}

/* arcs sorted by tail, stable (input order kept among a node's arcs), as costgraph.py's _csr; ec holds the
 * costs column by column (objective c of edge e at c * rows + e), the arcs get them row by row */
static int csr(int n, int64_t arcs, const int32_t *tails, const int32_t *heads, const int32_t *edge, int k,
               const double *ec, int64_t rows, int32_t **indptr, int32_t **out_heads, double **out_costs) {
    *indptr = calloc((size_t)n + 1, sizeof(int32_t));
    *out_heads = malloc(sizeof(int32_t) * (size_t)(arcs ? arcs : 1));
    *out_costs = malloc(sizeof(double) * (size_t)(arcs ? arcs : 1) * (size_t)k);
    int32_t *fill = malloc(sizeof(int32_t) * (size_t)n + 1);
    if (!*indptr || !*out_heads || !*out_costs || !fill) { free(fill); return -1; }
    for (int64_t a = 0; a < arcs; a++) (*indptr)[tails[a] + 1]++;
    for (int i = 0; i < n; i++) (*indptr)[i + 1] += (*indptr)[i];
    memcpy(fill, *indptr, sizeof(int32_t) * (size_t)n);
    for (int64_t a = 0; a < arcs; a++) {
        int32_t at = fill[tails[a]]++;
        (*out_heads)[at] = heads[a];
        for (int c = 0; c < k; c++) (*out_costs)[(int64_t)at * k + c] = ec[(int64_t)c * rows + edge[a]];
    }
    free(fill);
    return 0;
}

/* ---- Dijkstra on the reverse graph, one objective at a time: h[node * k + i] */
typedef struct { double d; int32_t node; } Item;

static int item_less(Item a, Item b) { return a.d < b.d || (a.d == b.d && a.node < b.node); }

static int lower_bounds(int n, int k, const int32_t *indptr, const int32_t *heads, const double *costs, int goal,
                        double *h) {
    Item *heap = NULL;
    int64_t len = 0, cap = 0;
    double *dist = malloc(sizeof(double) * (size_t)n);
    if (!dist) return -1;
    for (int i = 0; i < k; i++) {
        for (int v = 0; v < n; v++) dist[v] = INFINITY;
        dist[goal] = 0.0;
        len = 0;
        if (grow((void **)&heap, &cap, 1, sizeof(Item))) { free(dist); return -1; }
        heap[len++] = (Item){0.0, goal};
        while (len) {
            Item top = heap[0];
            Item last = heap[--len];
            int64_t at = 0;
            for (;;) {  /* sift the last item down from the root */
                int64_t c = 2 * at + 1;
                if (c >= len) break;
                if (c + 1 < len && item_less(heap[c + 1], heap[c])) c++;
                if (!item_less(heap[c], last)) break;
                heap[at] = heap[c];
                at = c;
            }
            if (len) heap[at] = last;
            if (top.d > dist[top.node]) continue;
            for (int32_t a = indptr[top.node]; a < indptr[top.node + 1]; a++) {
                double nd = top.d + costs[(int64_t)a * k + i];
                int32_t w = heads[a];
                if (nd < dist[w]) {
                    dist[w] = nd;
                    if (grow((void **)&heap, &cap, len + 1, sizeof(Item))) { free(dist); free(heap); return -1; }
                    int64_t j = len++;
                    Item it = {nd, w};
                    while (j > 0 && item_less(it, heap[(j - 1) / 2])) { heap[j] = heap[(j - 1) / 2]; j = (j - 1) / 2; }
                    heap[j] = it;
                }
            }
        }
        for (int v = 0; v < n; v++) h[(int64_t)v * k + i] = dist[v];
    }
    free(dist);
    free(heap);
    return 0;
}

/* ---- the label queue: queued labels in a pool, a binary heap of pool indices (lexicographic f, then age) */
typedef struct {
    int k;
    double *f, *g;   /* per queued label: k doubles each */
    int32_t *node;
    int64_t *parent; /* the expanded label it extends (-1: the start) */
    int64_t len, cap;
    int64_t *heap;
    int64_t hlen, hcap;
} Queue;

static int q_less(const Queue *q, int64_t a, int64_t b) {
    const double *fa = q->f + a * q->k, *fb = q->f + b * q->k;
    for (int c = 0; c < q->k; c++) {
        if (fa[c] < fb[c]) return 1;
        if (fa[c] > fb[c]) return 0;
    }
    return a < b;
}

static int q_push(Queue *q, const double *f, const double *g, int32_t node, int64_t parent) {
    int64_t cap = q->cap;
    if (q->len + 1 > cap) {
        int64_t c = cap;
        if (grow((void **)&q->node, &c, q->len + 1, sizeof(int32_t))) return -1;
        c = cap;
        if (grow((void **)&q->parent, &c, q->len + 1, sizeof(int64_t))) return -1;
        c = cap;
        if (grow((void **)&q->f, &c, q->len + 1, sizeof(double) * (size_t)q->k)) return -1;
        c = cap;
        if (grow((void **)&q->g, &c, q->len + 1, sizeof(double) * (size_t)q->k)) return -1;
        q->cap = c;
    }
    int64_t id = q->len++;
    memcpy(q->f + id * q->k, f, sizeof(double) * (size_t)q->k);
    memcpy(q->g + id * q->k, g, sizeof(double) * (size_t)q->k);
    q->node[id] = node;
    q->parent[id] = parent;
    if (grow((void **)&q->heap, &q->hcap, q->hlen + 1, sizeof(int64_t))) return -1;
    int64_t j = q->hlen++;
    while (j > 0 && q_less(q, id, q->heap[(j - 1) / 2])) { q->heap[j] = q->heap[(j - 1) / 2]; j = (j - 1) / 2; }
    q->heap[j] = id;
    return 0;
}

static int64_t q_pop(Queue *q) {
    int64_t top = q->heap[0];
    int64_t last = q->heap[--q->hlen];
    int64_t at = 0;
    for (;;) {
        int64_t c = 2 * at + 1;
        if (c >= q->hlen) break;
        if (c + 1 < q->hlen && q_less(q, q->heap[c + 1], q->heap[c])) c++;
        if (!q_less(q, q->heap[c], last)) break;
        q->heap[at] = q->heap[c];
        at = c;
    }
    if (q->hlen) q->heap[at] = last;
    return top;
}

static int record(Result *r, const double *g, int64_t label, const int32_t *label_node, const int64_t *label_parent) {
    int64_t hops = 0;
    for (int64_t l = label; l >= 0; l = label_parent[l]) hops++;
    if (grow((void **)&r->sol_costs, &r->solcap, r->nsol + 1, sizeof(double) * (size_t)r->k)) return -1;
    int64_t offcap = r->solcap;  /* sol_off has room for solcap + 1 */
    void *off = realloc(r->sol_off, sizeof(int64_t) * (size_t)(offcap + 1));
    if (!off) return -1;
    r->sol_off = off;
    if (grow((void **)&r->sol_nodes, &r->nodes_cap, r->nodes_len + hops, sizeof(int32_t))) return -1;
    memcpy(r->sol_costs + r->nsol * r->k, g, sizeof(double) * (size_t)r->k);
    int64_t at = r->nodes_len + hops;
    for (int64_t l = label; l >= 0; l = label_parent[l]) r->sol_nodes[--at] = label_node[l];
    r->nodes_len += hops;
    r->nsol++;
    r->sol_off[0] = 0;
    r->sol_off[r->nsol] = r->nodes_len;
    return 0;
}

/* The search. eu/ev: dense endpoints of m edges, ec: their k costs column by column; s, t dense. max_solutions < 0: all.
 * Returns 0 and a Result in *out, or -1 (out of memory, or k out of range). */
int mosp_search(int n, int64_t m, int k, const int32_t *eu, const int32_t *ev, const double *ec, int directed,
                int s, int t, int64_t max_solutions, void **out) {
    *out = NULL;
    if (k < 1 || k > 64 || n < 1) return -1;
    int dim = k - 1;
    int64_t arcs = directed ? m : 2 * m;
    int32_t *tails = malloc(sizeof(int32_t) * (size_t)(arcs ? arcs : 1));
    int32_t *hd = malloc(sizeof(int32_t) * (size_t)(arcs ? arcs : 1));
    int32_t *edge = malloc(sizeof(int32_t) * (size_t)(arcs ? arcs : 1));
    int32_t *indptr = NULL, *heads = NULL, *rindptr = NULL, *rheads = NULL, *label_node = NULL;
    double *costs = NULL, *rcosts = NULL, *h = NULL;
    int64_t *label_parent = NULL;
    int64_t labels = 0, lcap = 0, pcap = 0;
    Front *fronts = NULL;
    Front solutions = {0};
    Queue q = {0};
    Result *r = calloc(1, sizeof(Result));
    double *gnew = malloc(sizeof(double) * (size_t)k * 3);
    int status = -1;
    if (!tails || !hd || !edge || !r || !gnew) goto done;
    r->k = k;
    for (int64_t e = 0; e < m; e++) {
        tails[e] = eu[e]; hd[e] = ev[e]; edge[e] = (int32_t)e;
        if (!directed) { tails[m + e] = ev[e]; hd[m + e] = eu[e]; edge[m + e] = (int32_t)e; }
    }
    if (csr(n, arcs, tails, hd, edge, k, ec, m, &indptr, &heads, &costs)) goto done;
    if (directed) {
        if (csr(n, arcs, hd, tails, edge, k, ec, m, &rindptr, &rheads, &rcosts)) goto done;
    }
    h = malloc(sizeof(double) * (size_t)n * (size_t)k);
    fronts = calloc((size_t)n, sizeof(Front));
    if (!h || !fronts) goto done;
    if (lower_bounds(n, k, directed ? rindptr : indptr, directed ? rheads : heads, directed ? rcosts : costs, t, h))
        goto done;
    r->sol_off = calloc(1, sizeof(int64_t));
    if (!r->sol_off) goto done;
    status = 0;
    if (isinf(h[(int64_t)s * k])) goto done;  /* the goal cannot be reached: no solutions */
    status = -1;
    q.k = k;
    double *zero = gnew + 2 * k;
    for (int c = 0; c < k; c++) zero[c] = 0.0;
    if (q_push(&q, h + (int64_t)s * k, zero, s, -1)) goto done;
    double *g = gnew, *fnew = gnew + k;
    double gpop[64], fpop[64];
    while (q.hlen) {
        int64_t id = q_pop(&q);
        memcpy(fpop, q.f + id * k, sizeof(double) * (size_t)k);
        memcpy(gpop, q.g + id * k, sizeof(double) * (size_t)k);
        int32_t v = q.node[id];
        int64_t parent = q.parent[id];
        if (dominated(&solutions, fpop + 1, dim) || dominated(&fronts[v], gpop + 1, dim)) continue;
        if (grow((void **)&label_node, &lcap, labels + 1, sizeof(int32_t))) goto done;
        if (grow((void **)&label_parent, &pcap, labels + 1, sizeof(int64_t))) goto done;
        int64_t label = labels++;
        label_node[label] = v;
        label_parent[label] = parent;
        if (add_front(&fronts[v], gpop + 1, dim)) goto done;
        if (v == t) {
            if (add_front(&solutions, gpop + 1, dim)) goto done;
            if (record(r, gpop, label, label_node, label_parent)) goto done;
            if (max_solutions >= 0 && r->nsol >= max_solutions) break;
            continue;  /* a path through the goal and back would have a loop */
        }
        int32_t parent_node = parent >= 0 ? label_node[parent] : -1;
        for (int32_t a = indptr[v]; a < indptr[v + 1]; a++) {
            int32_t w = heads[a];
            const double *hw = h + (int64_t)w * k;
            if (w == parent_node || hw[0] == INFINITY) continue;
            const double *ca = costs + (int64_t)a * k;
            for (int c = 0; c < k; c++) { g[c] = gpop[c] + ca[c]; fnew[c] = g[c] + hw[c]; }
            if (dominated(&solutions, fnew + 1, dim) || dominated(&fronts[w], g + 1, dim)) continue;
            if (q_push(&q, fnew, g, w, label)) goto done;
        }
    }
    status = 0;
done:
    if (r) r->expanded = labels;
    if (status == 0) { *out = r; r = NULL; }
    if (r) { free(r->sol_costs); free(r->sol_off); free(r->sol_nodes); free(r); }
    if (fronts) for (int v = 0; v < n; v++) free(fronts[v].v);
    free(fronts); free(solutions.v);
    free(q.f); free(q.g); free(q.node); free(q.parent); free(q.heap);
    free(tails); free(hd); free(edge); free(indptr); free(heads); free(costs);
    free(rindptr); free(rheads); free(rcosts); free(h); free(label_node); free(label_parent); free(gnew);
    return status;
}

/* solutions, total path nodes, labels expanded */
void mosp_sizes(const void *handle, int64_t *sizes) {
    const Result *r = handle;
    sizes[0] = r->nsol;
    sizes[1] = r->nodes_len;
    sizes[2] = r->expanded;
}

/* costs: nsol * k, offsets: nsol + 1, nodes: the paths' dense nodes one after another */
void mosp_copy(const void *handle, double *costs, int64_t *offsets, int32_t *nodes) {
    const Result *r = handle;
    if (r->nsol) memcpy(costs, r->sol_costs, sizeof(double) * (size_t)(r->nsol * r->k));
    memcpy(offsets, r->sol_off, sizeof(int64_t) * (size_t)(r->nsol + 1));
    if (r->nodes_len) memcpy(nodes, r->sol_nodes, sizeof(int32_t) * (size_t)r->nodes_len);
}

void mosp_free(void *handle) {
    Result *r = handle;
    if (!r) return;
    free(r->sol_costs);
    free(r->sol_off);
    free(r->sol_nodes);
    free(r);
}
