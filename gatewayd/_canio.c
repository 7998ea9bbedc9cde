/*
 * Compiled receive and send paths of python-can's udp_multicast bus (gatewayd/canio.py).
 *
 * Receive: one call drains
 * the socket with recvmmsg() and unpacks each datagram — one msgpack map, the keys of
 * ``can.interfaces.udp_multicast.utils.pack_message`` — into a gatewayd ``Frame``, with the
 * kernel receive time (SO_TIMESTAMPNS) when python-can enabled it.
 *
 * ``canio.unpack_datagram`` is the reference. This code decodes only the plain shape python-can
 * writes (a map of string keys whose values are nil, bool, int, float or bin/str); a datagram of
 * any other shape is handed back as (bytes, t) for the reference to judge, so both paths accept
 * and refuse exactly the same datagrams (tests/unit/test_canio_kernel.py feeds both the same
 * datagrams).
 *
 * Send: one sendmmsg() for a burst of frames, each packed byte for byte as canio.pack_datagram
 * packs it (the reference; a test compares the bytes).
 *
 * Plain CPython C API; the GIL is held throughout (the sockets are non-blocking).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <errno.h>
#include <string.h>
#include <time.h>
#include <arpa/inet.h>
#include <netinet/in.h>
#include <sys/socket.h>
#include <sys/uio.h>

#define CHUNK 64                       /* datagrams per recvmmsg() */
#define MAX_ID_EXT 0x1FFFFFFFLL
#define MAX_ID_STD 0x7FFLL


/* ---------------------------------------------------------------------------------------------
 * msgpack, the subset python-can writes
 * ------------------------------------------------------------------------------------------- */
enum { V_NIL, V_BOOL, V_INT, V_UINT, V_FLOAT, V_BIN, V_STR };

typedef struct {
    int kind;
    long long i;                       /* V_BOOL (0/1), V_INT */
    unsigned long long u;              /* V_UINT */
    const unsigned char *p;            /* V_BIN, V_STR */
    size_t n;
} Val;

static inline unsigned long long
be(const unsigned char *p, int n)
{
    unsigned long long v = 0;
    for (int k = 0; k < n; k++)
        v = (v << 8) | p[k];
    return v;
}

/* One value at *pos; 0 when it is not of the plain subset (or truncated). */
static int
read_val(const unsigned char *b, size_t len, size_t *pos, Val *v)
{
    size_t i = *pos;
    if (i >= len)
        return 0;
    unsigned char c = b[i++];
    size_t need = 0, hdr = 0;
    if (c <= 0x7f) { v->kind = V_INT; v->i = c; }
    else if (c >= 0xe0) { v->kind = V_INT; v->i = (signed char)c; }
    else if (c == 0xc0) { v->kind = V_NIL; }
    else if (c == 0xc2 || c == 0xc3) { v->kind = V_BOOL; v->i = c == 0xc3; }
    else if (c >= 0xa0 && c <= 0xbf) { v->kind = V_STR; need = c & 0x1f; }
    else {
        switch (c) {
        case 0xcc: case 0xcd: case 0xce: case 0xcf: {       /* uint 8/16/32/64 */
            int n = 1 << (c - 0xcc);
            if (i + n > len) return 0;
            v->kind = V_UINT; v->u = be(b + i, n); i += n;
            break;
        }
        case 0xd0: case 0xd1: case 0xd2: case 0xd3: {       /* int 8/16/32/64 */
            int n = 1 << (c - 0xd0);
            if (i + n > len) return 0;
            unsigned long long u = be(b + i, n); i += n;
            if (n < 8 && (u >> (8 * n - 1)) & 1)             /* sign-extend */
                u |= ~0ULL << (8 * n);
            v->kind = V_INT; v->i = (long long)u;
            break;
        }
        case 0xca: if (i + 4 > len) return 0; v->kind = V_FLOAT; i += 4; break;
        case 0xcb: if (i + 8 > len) return 0; v->kind = V_FLOAT; i += 8; break;
        case 0xc4: v->kind = V_BIN; hdr = 1; break;
        case 0xc5: v->kind = V_BIN; hdr = 2; break;
        case 0xc6: v->kind = V_BIN; hdr = 4; break;
        case 0xd9: v->kind = V_STR; hdr = 1; break;
        case 0xda: v->kind = V_STR; hdr = 2; break;
        case 0xdb: v->kind = V_STR; hdr = 4; break;
        default: return 0;                                  /* arrays, maps, ext: the reference */
        }
        if (hdr) {
            if (i + hdr > len) return 0;
            need = (size_t)be(b + i, (int)hdr); i += hdr;
        }
    }
    if (v->kind == V_BIN || v->kind == V_STR) {
        if (need > len - i) return 0;
        v->p = b + i; v->n = need; i += need;
        if (v->kind == V_STR)                   /* non-ASCII text: the reference checks UTF-8 */
            for (size_t k = 0; k < need; k++)
                if (v->p[k] & 0x80) return 0;
    }
    *pos = i;
    return 1;
}

/* Truthiness of a flag value as Python's bool(); -1: not a plain flag (the reference decides). */
static int
truth(const Val *v)
{
    switch (v->kind) {
    case V_NIL: return 0;
    case V_BOOL: case V_INT: return v->i != 0;
    case V_UINT: return v->u != 0;
    default: return -1;
    }
}

#define KEY(name) (kn == sizeof(name) - 1 && memcmp(k, name, kn) == 0)

/*
 * The frame of one datagram as unpack_datagram() builds it: 1 and *out set (a Frame, or None
 * for a datagram that is not a valid frame), 2 for a valid standard frame whose id is not set
 * in ``accept`` (a 2048-bit map; NULL: every id), or 0 when the reference must judge it.
 */
static int
decode(const unsigned char *b, size_t len, double t, int fd_bus, PyObject *frame_type,
       const unsigned char *accept, PyObject **out)
{
    size_t pos = 0, npairs;
    if (len == 0) return 0;
    unsigned char c = b[pos++];
    if (c >= 0x80 && c <= 0x8f) npairs = c & 0x0f;
    else if (c == 0xde && len >= 3) { npairs = (size_t)be(b + 1, 2); pos = 3; }
    else return 0;
    Val aid = {0}, data = {0}, dlc = {0};
    int have_aid = 0, have_data = 0, have_dlc = 0;
    int ext = 1, rtr = 0, err = 0, is_fd = 0;           /* the reference's defaults */
    for (size_t k_i = 0; k_i < npairs; k_i++) {
        Val kv, v;
        if (!read_val(b, len, &pos, &kv) || kv.kind != V_STR) return 0;
        if (!read_val(b, len, &pos, &v)) return 0;
        const char *k = (const char *)kv.p;
        size_t kn = kv.n;
        int f;
        if (KEY("arbitration_id")) { aid = v; have_aid = 1; }
        else if (KEY("data")) { data = v; have_data = 1; }
        else if (KEY("dlc")) { dlc = v; have_dlc = 1; }
        else if (KEY("is_extended_id")) { if ((f = truth(&v)) < 0) return 0; ext = f; }
        else if (KEY("is_remote_frame")) { if ((f = truth(&v)) < 0) return 0; rtr = f; }
        else if (KEY("is_error_frame")) { if ((f = truth(&v)) < 0) return 0; err = f; }
        else if (KEY("is_fd")) { if ((f = truth(&v)) < 0) return 0; is_fd = f; }
        /* timestamp, channel, bitrate_switch, error_state_indicator, others: read and ignored */
    }
    if (pos != len) return 0;                           /* trailing bytes: msgpack's ExtraData */
    if (!have_aid || !have_data) return 0;
    if (data.kind != V_BIN) return 0;
    if (have_dlc && dlc.kind != V_INT && dlc.kind != V_UINT && dlc.kind != V_NIL) return 0;
    long long id;
    if (aid.kind == V_INT) id = aid.i;
    else if (aid.kind == V_UINT) id = aid.u > (unsigned long long)MAX_ID_EXT ? -1 : (long long)aid.u;
    else return 0;                                      /* bool, float, …: the reference says no */
    if (id < 0 || id > (ext ? MAX_ID_EXT : MAX_ID_STD) || data.n > (size_t)(is_fd ? 64 : 8)
            || (is_fd && !fd_bus)) {
        Py_INCREF(Py_None);
        *out = Py_None;
        return 1;
    }
    if (accept != NULL && !ext && !((accept[id >> 3] >> (id & 7)) & 1)) {
        *out = NULL;                                    /* an id the reader does not take */
        return 2;
    }
    PyObject *args[8];
    args[0] = PyLong_FromLongLong(id);
    args[1] = PyBytes_FromStringAndSize((const char *)data.p, (Py_ssize_t)data.n);
    args[2] = PyFloat_FromDouble(t);
    args[3] = PyBool_FromLong(ext);
    args[4] = PyBool_FromLong(rtr);
    args[5] = PyBool_FromLong(err);
    if (!have_dlc) args[6] = PyLong_FromSize_t(data.n);
    else if (dlc.kind == V_NIL) { Py_INCREF(Py_None); args[6] = Py_None; }
    else if (dlc.kind == V_INT) args[6] = PyLong_FromLongLong(dlc.i);
    else args[6] = PyLong_FromUnsignedLongLong(dlc.u);
    args[7] = PyBool_FromLong(is_fd);
    PyObject *f = NULL;
    int ok = 1;
    for (int k = 0; k < 8; k++)
        if (args[k] == NULL) ok = 0;
    if (ok)
        f = PyObject_Vectorcall(frame_type, args, 8, NULL);
    for (int k = 0; k < 8; k++)
        Py_XDECREF(args[k]);
    if (f == NULL) {
        *out = NULL;
        return -1;                                      /* a Python error is set */
    }
    *out = f;
    return 1;
}

static double
now_s(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_REALTIME, &ts);
    return (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
}

/*
 * drain_udp(fd, buffer, bufsize, max_frames, timestamps, fd_bus, frame_type[, accept])
 *     -> (items, malformed, undecided, errno, filtered)
 *
 * buffer: a writable buffer of the caller's (a bytearray per reader), at least bufsize bytes;
 * up to len(buffer) // bufsize datagrams (≤ 64) are received per recvmmsg(). Its own, because
 * building a Frame runs Python code, during which another thread may drain another socket.
 *
 * items: the datagrams in arrival order, each a Frame, or (bytes, t) where the reference must
 * decide (``undecided`` of them); malformed: datagrams that are not frames (skipped); errno: 0,
 * or the receive error when nothing was read (with datagrams read, they are returned and the
 * next call reports it). accept: None, or 256 bytes, bit (id & 7) of byte id >> 3 set for each
 * standard id to keep; the others are skipped before a Frame is built (``filtered``).
 */
static PyObject *
drain_udp(PyObject *self, PyObject *args)
{
    (void)self;
    int fd, want_ts, fd_bus;
    Py_buffer rx;
    Py_ssize_t bufsize, max_frames;
    PyObject *frame_type, *accept_obj = Py_None;
    if (!PyArg_ParseTuple(args, "iw*nnppO|O:drain_udp", &fd, &rx, &bufsize, &max_frames, &want_ts,
                          &fd_bus, &frame_type, &accept_obj))
        return NULL;
    const unsigned char *accept = NULL;
    if (accept_obj != Py_None) {
        if (!PyBytes_Check(accept_obj) || PyBytes_GET_SIZE(accept_obj) != 256) {
            PyBuffer_Release(&rx);
            PyErr_SetString(PyExc_ValueError, "drain_udp: accept must be None or 256 bytes");
            return NULL;
        }
        accept = (const unsigned char *)PyBytes_AS_STRING(accept_obj);
    }
    if (bufsize <= 0 || max_frames <= 0 || rx.len < bufsize) {
        PyBuffer_Release(&rx);
        PyErr_SetString(PyExc_ValueError,
                        "drain_udp: bufsize and max_frames must be positive, the buffer >= bufsize");
        return NULL;
    }
    Py_ssize_t slots = rx.len / bufsize < CHUNK ? rx.len / bufsize : CHUNK;
    char *base = (char *)rx.buf;
    PyObject *items = PyList_New(0);
    if (items == NULL) {
        PyBuffer_Release(&rx);
        return NULL;
    }
    struct mmsghdr msgs[CHUNK];
    struct iovec iov[CHUNK];
    union { char b[CMSG_SPACE(sizeof(struct timespec))]; struct cmsghdr align; } ctl[CHUNK];
    Py_ssize_t malformed = 0, undecided = 0, filtered = 0;
    int err = 0;
    while (PyList_GET_SIZE(items) < max_frames) {        /* (malformed datagrams do not count) */
        Py_ssize_t room = max_frames - PyList_GET_SIZE(items);
        unsigned int want = (unsigned int)(room < slots ? room : slots);
        for (unsigned int k = 0; k < want; k++) {
            iov[k].iov_base = base + (size_t)k * (size_t)bufsize;
            iov[k].iov_len = (size_t)bufsize;
            memset(&msgs[k].msg_hdr, 0, sizeof(struct msghdr));
            msgs[k].msg_hdr.msg_iov = &iov[k];
            msgs[k].msg_hdr.msg_iovlen = 1;
            if (want_ts) {
                msgs[k].msg_hdr.msg_control = ctl[k].b;
                msgs[k].msg_hdr.msg_controllen = sizeof(ctl[k].b);
            }
        }
        int n = recvmmsg(fd, msgs, want, MSG_DONTWAIT, NULL);
        if (n < 0) {
            if (errno == EINTR)
                continue;
            if (errno != EAGAIN && errno != EWOULDBLOCK && PyList_GET_SIZE(items) == 0)
                err = errno;                /* with frames read: they go first, the next call fails */
            break;
        }
        for (int k = 0; k < n; k++) {
            double t = -1.0;
            if (want_ts) {
                for (struct cmsghdr *cm = CMSG_FIRSTHDR(&msgs[k].msg_hdr); cm != NULL;
                     cm = CMSG_NXTHDR(&msgs[k].msg_hdr, cm)) {
                    if (cm->cmsg_level == SOL_SOCKET && cm->cmsg_type == SCM_TIMESTAMPNS
                            && cm->cmsg_len >= CMSG_LEN(sizeof(struct timespec))) {
                        struct timespec ts;
                        memcpy(&ts, CMSG_DATA(cm), sizeof ts);
                        t = (double)ts.tv_sec + (double)ts.tv_nsec * 1e-9;
                        break;
                    }
                }
            }
            if (t < 0)
                t = now_s();                                 /* no kernel time: now, as time.time() */
            const unsigned char *b = (const unsigned char *)iov[k].iov_base;
            size_t len = msgs[k].msg_len;
            PyObject *f = NULL;
            int r = decode(b, len, t, fd_bus, frame_type, accept, &f);
            if (r == 2) {
                filtered++;
                continue;
            }
            if (r < 0) {
                Py_DECREF(items);
                PyBuffer_Release(&rx);
                return NULL;
            }
            if (r == 0) {                                    /* the reference decides */
                f = Py_BuildValue("(y#d)", (const char *)b, (Py_ssize_t)len, t);
                if (f == NULL) {
                    Py_DECREF(items);
                    PyBuffer_Release(&rx);
                    return NULL;
                }
                undecided++;
            } else if (f == Py_None) {
                Py_DECREF(f);
                malformed++;
                continue;
            }
            if (PyList_Append(items, f) < 0) {
                Py_DECREF(f);
                Py_DECREF(items);
                PyBuffer_Release(&rx);
                return NULL;
            }
            Py_DECREF(f);
        }
        if ((unsigned int)n < want)
            break;                                           /* drained */
    }
    PyBuffer_Release(&rx);
    return Py_BuildValue("(Nnnin)", items, malformed, undecided, err, filtered);
}


/* ---------------------------------------------------------------------------------------------
 * Send: python-can's datagram, as canio.pack_datagram (msgpack.Packer(use_bin_type=True) of the
 * same 11 keys in the same order)
 * ------------------------------------------------------------------------------------------- */
#define DGRAM_MAX 512                  /* 11 keys, a float, two ints and at most 64 data bytes */

static unsigned char *
put_str(unsigned char *o, const char *k)
{
    size_t n = strlen(k);              /* (all keys are shorter than 32: fixstr) */
    *o++ = (unsigned char)(0xa0 | n);
    memcpy(o, k, n);
    return o + n;
}

static unsigned char *
put_uint(unsigned char *o, unsigned long long v)
{
    if (v < 128) { *o++ = (unsigned char)v; return o; }
    int n;
    if (v < 256) { *o++ = 0xcc; n = 1; }
    else if (v < 65536) { *o++ = 0xcd; n = 2; }
    else if (v < 4294967296ULL) { *o++ = 0xce; n = 4; }
    else { *o++ = 0xcf; n = 8; }
    for (int k = n - 1; k >= 0; k--)
        *o++ = (unsigned char)(v >> (8 * k));
    return o;
}

static size_t
pack_frame(unsigned char *buf, double t, unsigned long aid, int ext, int rtr,
           const unsigned char *data, size_t n)
{
    unsigned char *o = buf;
    *o++ = 0x8b;                                         /* fixmap, 11 pairs */
    o = put_str(o, "timestamp");
    *o++ = 0xcb;
    unsigned long long bits;
    memcpy(&bits, &t, 8);
    for (int k = 7; k >= 0; k--)
        *o++ = (unsigned char)(bits >> (8 * k));
    o = put_str(o, "arbitration_id");
    o = put_uint(o, aid);
    o = put_str(o, "is_extended_id");
    *o++ = ext ? 0xc3 : 0xc2;
    o = put_str(o, "is_remote_frame");
    *o++ = rtr ? 0xc3 : 0xc2;
    o = put_str(o, "is_error_frame");
    *o++ = 0xc2;
    o = put_str(o, "channel");
    *o++ = 0xc0;
    o = put_str(o, "dlc");
    o = put_uint(o, n);
    o = put_str(o, "data");
    *o++ = 0xc4;                                         /* bin8 */
    *o++ = (unsigned char)n;
    memcpy(o, data, n);
    o += n;
    o = put_str(o, "is_fd");
    *o++ = 0xc2;
    o = put_str(o, "bitrate_switch");
    *o++ = 0xc2;
    o = put_str(o, "error_state_indicator");
    *o++ = 0xc2;
    return (size_t)(o - buf);
}

/* The frame's (id, data, ext, rtr) from its attributes; 0 with an exception set. */
static int
frame_fields(PyObject *f, unsigned long *aid, Py_buffer *data, int *ext, int *rtr)
{
    PyObject *a = PyObject_GetAttrString(f, "arbitration_id");
    if (a == NULL) return 0;
    *aid = PyLong_AsUnsignedLong(a);
    Py_DECREF(a);
    if (PyErr_Occurred()) return 0;
    if (*aid > 0x1FFFFFFFUL) {
        PyErr_Format(PyExc_ValueError, "arbitration_id 0x%lX out of range", *aid);
        return 0;
    }
    PyObject *e = PyObject_GetAttrString(f, "is_extended_id");
    if (e == NULL) return 0;
    *ext = PyObject_IsTrue(e);
    Py_DECREF(e);
    PyObject *r = PyObject_GetAttrString(f, "is_remote_frame");
    if (r == NULL) return 0;
    *rtr = PyObject_IsTrue(r);
    Py_DECREF(r);
    if (*ext < 0 || *rtr < 0) return 0;
    PyObject *d = PyObject_GetAttrString(f, "data");
    if (d == NULL) return 0;
    int ok = PyObject_GetBuffer(d, data, PyBUF_SIMPLE) == 0;
    Py_DECREF(d);
    if (!ok) return 0;
    if (data->len > 64) {
        PyBuffer_Release(data);
        PyErr_SetString(PyExc_ValueError, "frame data longer than 64 bytes");
        return 0;
    }
    return 1;
}

/* pack_udp(arbitration_id, data, is_extended_id, is_remote_frame, timestamp) -> bytes */
static PyObject *
pack_udp(PyObject *self, PyObject *args)
{
    (void)self;
    unsigned long aid;
    Py_buffer data;
    int ext, rtr;
    double t;
    if (!PyArg_ParseTuple(args, "ky*ppd:pack_udp", &aid, &data, &ext, &rtr, &t))
        return NULL;
    if (data.len > 64 || aid > 0x1FFFFFFFUL) {
        PyBuffer_Release(&data);
        PyErr_SetString(PyExc_ValueError, "pack_udp: id or data out of range");
        return NULL;
    }
    unsigned char buf[DGRAM_MAX];
    size_t n = pack_frame(buf, t, aid, ext, rtr, data.buf, (size_t)data.len);
    PyBuffer_Release(&data);
    return PyBytes_FromStringAndSize((const char *)buf, (Py_ssize_t)n);
}

/*
 * send_udp(fd, group, port, frames) -> (sent, failed, errno)
 *
 * Every frame (attributes arbitration_id, data, is_extended_id, is_remote_frame) as one
 * datagram to (group, port), in order, with sendmmsg(); a datagram the kernel refuses (buffer
 * full, …) is counted in ``failed`` (errno: the last such error) and the rest still go, as on a
 * bus where a frame is lost.
 */
static PyObject *
send_udp(PyObject *self, PyObject *args)
{
    (void)self;
    int fd, port;
    const char *group;
    PyObject *frames;
    if (!PyArg_ParseTuple(args, "isiO:send_udp", &fd, &group, &port, &frames))
        return NULL;
    PyObject *seq = PySequence_Fast(frames, "send_udp: frames must be a sequence");
    if (seq == NULL)
        return NULL;
    struct sockaddr_in dst;
    memset(&dst, 0, sizeof dst);
    dst.sin_family = AF_INET;
    dst.sin_port = htons((unsigned short)port);
    if (inet_pton(AF_INET, group, &dst.sin_addr) != 1) {
        Py_DECREF(seq);
        PyErr_Format(PyExc_ValueError, "send_udp: not an IPv4 address: %s", group);
        return NULL;
    }
    Py_ssize_t total = PySequence_Fast_GET_SIZE(seq), sent = 0, failed = 0;
    int last_err = 0;
    unsigned char bufs[CHUNK][DGRAM_MAX];                /* (per call: frame_fields runs Python code) */
    struct mmsghdr msgs[CHUNK];
    struct iovec iov[CHUNK];
    for (Py_ssize_t base = 0; base < total; base += CHUNK) {
        unsigned int m = (unsigned int)(total - base < CHUNK ? total - base : CHUNK);
        for (unsigned int k = 0; k < m; k++) {
            unsigned long aid;
            Py_buffer data;
            int ext, rtr;
            if (!frame_fields(PySequence_Fast_GET_ITEM(seq, base + k), &aid, &data, &ext, &rtr)) {
                Py_DECREF(seq);
                return NULL;
            }
            iov[k].iov_base = bufs[k];
            iov[k].iov_len = pack_frame(bufs[k], now_s(), aid, ext, rtr, data.buf, (size_t)data.len);
            PyBuffer_Release(&data);
            memset(&msgs[k].msg_hdr, 0, sizeof(struct msghdr));
            msgs[k].msg_hdr.msg_name = &dst;
            msgs[k].msg_hdr.msg_namelen = sizeof dst;
            msgs[k].msg_hdr.msg_iov = &iov[k];
            msgs[k].msg_hdr.msg_iovlen = 1;
        }
        unsigned int k = 0;
        while (k < m) {
            int r = sendmmsg(fd, msgs + k, m - k, MSG_DONTWAIT);
            if (r < 0) {
                if (errno == EINTR)
                    continue;
                last_err = errno;
                failed++;                                    /* this datagram is lost */
                k++;
                continue;
            }
            sent += r;
            k += (unsigned int)r;
        }
    }
    Py_DECREF(seq);
    return Py_BuildValue("(nni)", sent, failed, last_err);
}

static PyMethodDef methods[] = {
    {"drain_udp", drain_udp, METH_VARARGS,
     "drain_udp(fd, buffer, bufsize, max_frames, timestamps, fd_bus, frame_type[, accept]) -> "
     "(items, malformed, undecided, errno, filtered): every queued python-can udp_multicast datagram"},
    {"send_udp", send_udp, METH_VARARGS,
     "send_udp(fd, group, port, frames) -> (sent, failed, errno): the frames as python-can "
     "udp_multicast datagrams, one sendmmsg()"},
    {"pack_udp", pack_udp, METH_VARARGS,
     "pack_udp(arbitration_id, data, is_extended_id, is_remote_frame, timestamp) -> bytes: "
     "one datagram as send_udp packs it"},
    {NULL, NULL, 0, NULL},
};

static struct PyModuleDef module = {
    PyModuleDef_HEAD_INIT, "_canio",
    "Compiled udp_multicast receive and send paths of gatewayd.canio (references: "
    "canio.unpack_datagram, canio.pack_datagram).",
    -1, methods, NULL, NULL, NULL, NULL,
};

PyMODINIT_FUNC
PyInit__canio(void)
{
    return PyModule_Create(&module);
}
