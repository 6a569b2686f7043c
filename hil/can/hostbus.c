/* hostbus: a CAN (FD) bus between the processes of one machine, over AF_UNIX sequenced-packet
 * connections (hil/can/hostbus.py is the python-can interface around it; docs/hostbus.md).
 *
 * Every bus instance listens on one SOCK_SEQPACKET socket file in its channel's directory. A
 * sender keeps one connection to every other instance there and sends each frame on each of
 * them: one datagram, a canio_frame (canio.h) cut after its data. A receiver accepts the
 * connections and reads them all, oldest frame first (by the sender's time stamp).
 *
 * Why connections and not one datagram socket: a datagram socket queues at most
 * net.unix.max_dgram_qlen (10) datagrams from other sockets, whatever its buffer, so a receiver
 * 11 frames behind lost frames. A connected pair is limited only by the sender's SO_SNDBUF (the
 * kernel charges queued frames to the sender), which holds several hundred frames
 * (docs/hostbus.md, "The queue").
 *
 * Loss is never silent. A frame a receiver has no room for is counted by the sender for that
 * receiver, and the next frame that reaches it carries the count (`lost`), which the receiver
 * adds to its own `lost`: as SocketCAN's SO_RXQ_OVFL tells a socket what it lost.
 *
 * Threads: send and receive may run in two threads at once (each has its own lock, with
 * priority inheritance, as a real-time loop may share the bus with a Python thread); hb_wake()
 * may be called from any thread and makes a blocked hb_recv return -ESHUTDOWN.
 */
#define _GNU_SOURCE
#include <dirent.h>
#include <errno.h>
#include <fcntl.h>
#include <poll.h>
#include <pthread.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/epoll.h>
#include <sys/eventfd.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <sys/un.h>
#include <time.h>
#include <unistd.h>

#include "canio.h"
#include "clocks.h"

#define HB_MAX_PEERS 64
#define HB_MAX_CONNS 64
#define HB_NAME 48
#define HB_OWN 1024          /* frames of its own a bus with receive_own_messages may hold */
#define HB_MAX_FILTERS 32
#define HB_RACY_NS 20000000  /* a directory mtime this recent may hide a second change */
#define HB_LOOK_NS 1000000   /* a sender looks at its channel's directory at most this often */

typedef struct {
    char name[HB_NAME];
    int fd;
    uint32_t pending_lost;   /* frames lost for this peer, not yet told to it */
    int stalled;             /* it took nothing for a whole wait: frames for it are lost at once */
    uint64_t lost;           /* all frames lost for it */
} hb_peer;

#define HB_CONN_BUF 16        /* frames one read takes from a connection (recvmmsg) */
#define HB_DIRECT 2           /* with this many connections or fewer, read them without epoll */
#define HB_ACCEPT_NS 200000   /* ... and look for new ones this often */

typedef struct {
    int fd;
    int head, n;             /* buf[head .. head+n-1]: read from the connection, not yet returned */
    int empty;               /* the last read found nothing more queued */
    canio_frame buf[HB_CONN_BUF];
} hb_conn;

typedef struct {
    uint32_t id, mask;
    int ext;                 /* -1 either, 0 standard only, 1 extended only */
} hb_filter;

typedef struct hb_bus {
    int dir_fd;
    char dir[112];           /* the channel directory's path (an AF_UNIX address holds 107 bytes) */
    char name[HB_NAME];      /* this instance's socket file */
    int fd_ok;               /* receive FD frames (a classical bus ignores them, as SocketCAN does) */
    int own;                 /* receive_own_messages */
    int listen_fd, ep_fd, wake_fd, pend_fd;
    int sndbuf;
    int64_t poll_ns;         /* a receive that waits polls without blocking for this long first */
    volatile int closed;
    /* receive side */
    pthread_mutex_t rx_lock;
    hb_conn *conns[HB_MAX_CONNS];
    int n_conns;
    int64_t next_accept_ns;
    hb_filter filters[HB_MAX_FILTERS];
    int n_filters;           /* 0: every frame passes */
    uint64_t lost;           /* frames lost before reaching this receiver, as its senders told it */
    uint64_t malformed;      /* datagrams that were not a frame (skipped) */
    uint64_t received;
    /* its own frames (receive_own_messages) */
    pthread_mutex_t own_lock;
    canio_frame *own_q;      /* HB_OWN frames, allocated when `own` */
    int own_head, own_n;
    uint64_t own_lost;
    /* send side */
    pthread_mutex_t tx_lock;
    hb_peer peers[HB_MAX_PEERS];
    int n_peers;
    struct timespec scanned;
    int racy, rescan_now;
    int64_t next_look_ns;
    uint64_t sent, send_lost;
} hb_bus;


static void init_mutex(pthread_mutex_t *m)
{
    pthread_mutexattr_t a;
    pthread_mutexattr_init(&a);
    pthread_mutexattr_setprotocol(&a, PTHREAD_PRIO_INHERIT);
    pthread_mutex_init(m, &a);
    pthread_mutexattr_destroy(&a);
}

int hb_size(void) { return (int)sizeof(hb_bus); }

/* A bus on the listening socket file `name` in the directory `dir_fd` (this call takes neither
 * over: hb_close closes what hb_open opened). Returns NULL with errno set. */
hb_bus *hb_open(int dir_fd, const char *dir, const char *name, int fd_ok, int own, int sndbuf, int backlog)
{
    if (strlen(name) >= HB_NAME || strlen(dir) + 1 + strlen(name) >= sizeof ((struct sockaddr_un *)0)->sun_path) {
        errno = ENAMETOOLONG;
        return NULL;
    }
    hb_bus *b = calloc(1, sizeof *b);
    if (!b)
        return NULL;
    b->dir_fd = dir_fd;
    strcpy(b->dir, dir);
    strcpy(b->name, name);
    b->fd_ok = fd_ok;
    b->own = own;
    if (own && !(b->own_q = calloc(HB_OWN, sizeof *b->own_q))) {
        free(b);
        return NULL;
    }
    b->sndbuf = sndbuf;
    b->listen_fd = b->ep_fd = b->wake_fd = b->pend_fd = -1;
    b->rescan_now = 1;
    init_mutex(&b->rx_lock);
    init_mutex(&b->tx_lock);
    init_mutex(&b->own_lock);
    struct sockaddr_un addr = {.sun_family = AF_UNIX};
    snprintf(addr.sun_path, sizeof addr.sun_path, "%s/%s", dir, name);
    b->listen_fd = socket(AF_UNIX, SOCK_SEQPACKET | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    b->ep_fd = epoll_create1(EPOLL_CLOEXEC);
    b->wake_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    b->pend_fd = eventfd(0, EFD_NONBLOCK | EFD_CLOEXEC);
    if (b->listen_fd < 0 || b->ep_fd < 0 || b->wake_fd < 0 || b->pend_fd < 0)
        goto fail;
    if (bind(b->listen_fd, (struct sockaddr *)&addr, sizeof addr) < 0)
        goto fail;
    fchmodat(dir_fd, name, 0600, 0);
    if (listen(b->listen_fd, backlog) < 0)
        goto fail;
    struct epoll_event ev = {.events = EPOLLIN};
    ev.data.fd = b->listen_fd;
    epoll_ctl(b->ep_fd, EPOLL_CTL_ADD, b->listen_fd, &ev);
    ev.data.fd = b->wake_fd;
    epoll_ctl(b->ep_fd, EPOLL_CTL_ADD, b->wake_fd, &ev);
    ev.data.fd = b->pend_fd;
    epoll_ctl(b->ep_fd, EPOLL_CTL_ADD, b->pend_fd, &ev);
    return b;
fail:;
    int e = errno;
    if (b->listen_fd >= 0) {
        close(b->listen_fd);
        unlinkat(dir_fd, name, 0);
    }
    if (b->ep_fd >= 0)
        close(b->ep_fd);
    if (b->wake_fd >= 0)
        close(b->wake_fd);
    if (b->pend_fd >= 0)
        close(b->pend_fd);
    free(b->own_q);
    free(b);
    errno = e;
    return NULL;
}

/* The fd a caller may select()/poll() on: readable when a frame may be waiting (or a new member
 * has connected: a receive then returns none). */
int hb_fileno(hb_bus *b) { return b->ep_fd; }

void hb_wake(hb_bus *b)
{
    b->closed = 1;
    uint64_t one = 1;
    if (write(b->wake_fd, &one, sizeof one) < 0) { /* a counter at its maximum is awake already */ }
}

/* -- sending ----------------------------------------------------------------------------------- */

/* Whether process <pid> of socket file "<pid>-..." is gone (or a zombie). */
static int owner_gone(const char *name)
{
    char *end;
    long pid = strtol(name, &end, 10);
    if (end == name || *end != '-')
        return 0;
    char path[64], buf[512];
    snprintf(path, sizeof path, "/proc/%ld/stat", pid);
    int fd = open(path, O_RDONLY | O_CLOEXEC);
    if (fd < 0)
        return errno == ENOENT;
    ssize_t n = read(fd, buf, sizeof buf - 1);
    close(fd);
    if (n <= 0)
        return 0;
    buf[n] = 0;
    char *p = strrchr(buf, ')');
    return p && p[1] == ' ' && (p[2] == 'Z' || p[2] == 'X');
}

static int connect_peer(hb_bus *b, const char *name)
{
    struct sockaddr_un addr = {.sun_family = AF_UNIX};
    if (strlen(b->dir) + 1 + strlen(name) >= sizeof addr.sun_path)
        return -1;
    snprintf(addr.sun_path, sizeof addr.sun_path, "%s/%s", b->dir, name);
    int fd = socket(AF_UNIX, SOCK_SEQPACKET | SOCK_NONBLOCK | SOCK_CLOEXEC, 0);
    if (fd < 0)
        return -1;
    if (b->sndbuf > 0)
        setsockopt(fd, SOL_SOCKET, SO_SNDBUF, &b->sndbuf, sizeof b->sndbuf);
    if (connect(fd, (struct sockaddr *)&addr, sizeof addr) < 0) {
        int e = errno;
        close(fd);
        if ((e == ECONNREFUSED || e == ENOENT) && owner_gone(name))
            unlinkat(b->dir_fd, name, 0);  /* a socket file its dead process left */
        return -1;
    }
    return fd;
}

static void drop_peer(hb_bus *b, int i)
{
    close(b->peers[i].fd);
    b->peers[i] = b->peers[--b->n_peers];
    b->rescan_now = 1;
}

/* The channel's members, listed again when the directory changed. */
static void rescan(hb_bus *b)
{
    struct stat st;
    int64_t now = mono_ns();
    if (!b->rescan_now && now < b->next_look_ns)
        return;  /* a member that joins is seen within HB_LOOK_NS; one that leaves, at once */
    b->next_look_ns = now + HB_LOOK_NS;
    if (fstat(b->dir_fd, &st) < 0)
        return;
    if (!b->rescan_now && !b->racy && st.st_mtim.tv_sec == b->scanned.tv_sec
        && st.st_mtim.tv_nsec == b->scanned.tv_nsec)
        return;
    int dfd = openat(b->dir_fd, ".", O_RDONLY | O_DIRECTORY | O_CLOEXEC);
    if (dfd < 0)
        return;
    DIR *d = fdopendir(dfd);
    if (!d) {
        close(dfd);
        return;
    }
    char seen[HB_MAX_PEERS];
    memset(seen, 0, sizeof seen);
    struct dirent *e;
    while ((e = readdir(d)) != NULL) {
        size_t n = strlen(e->d_name);
        if (n < 6 || n >= HB_NAME || strcmp(e->d_name + n - 5, ".sock") || !strcmp(e->d_name, b->name))
            continue;
        int i;
        for (i = 0; i < b->n_peers; i++)
            if (!strcmp(b->peers[i].name, e->d_name))
                break;
        if (i < b->n_peers) {
            seen[i] = 1;
            continue;
        }
        if (b->n_peers == HB_MAX_PEERS)
            continue;
        int fd = connect_peer(b, e->d_name);
        if (fd < 0)
            continue;
        hb_peer *p = &b->peers[b->n_peers];
        memset(p, 0, sizeof *p);
        strcpy(p->name, e->d_name);
        p->fd = fd;
        seen[b->n_peers++] = 1;
    }
    closedir(d);
    for (int i = b->n_peers - 1; i >= 0; i--)
        if (!seen[i])
            drop_peer(b, i);  /* its file is gone: it left the channel */
    b->scanned = st.st_mtim;
    b->racy = real_ns() - ((int64_t)st.st_mtim.tv_sec * 1000000000 + st.st_mtim.tv_nsec) < HB_RACY_NS;
    b->rescan_now = 0;
}

static int wire_size(const canio_frame *f)
{
    return CANIO_HEADER + ((f->can_id & CANIO_RTR_FLAG) ? 0 : f->len);
}

static void own_push(hb_bus *b, const canio_frame *f)
{
    pthread_mutex_lock(&b->own_lock);
    if (b->own_n == HB_OWN) {
        b->own_lost++;
    } else {
        b->own_q[(b->own_head + b->own_n) % HB_OWN] = *f;
        b->own_n++;
        uint64_t one = 1;
        if (write(b->pend_fd, &one, sizeof one) < 0) { /* already signalled */ }
    }
    pthread_mutex_unlock(&b->own_lock);
}

/* Send `f` (its stamp and `lost` are set here) to every other member of the channel.
 *
 * A receiver whose queue is full gets the frame once it has room, within `timeout_ns` (0: not
 * at all, < 0: no limit). `soft`: a receiver that took nothing for that long counts as stopped,
 * and frames for it are lost at once (counted, and told to it) until one reaches it again, so a
 * member that never reads costs one wait, not one per frame. Returns 0, 1 (lost for at least
 * one receiver), 2 (hard: a receiver did not take it within timeout_ns; lost for it), or -errno. */
int hb_send(hb_bus *b, const canio_frame *in, int64_t timeout_ns, int soft)
{
    if (b->closed)
        return -ESHUTDOWN;
    canio_frame f;
    memcpy(&f, in, CANIO_HEADER);  /* `in` may be cut after its data, as on the wire */
    if (f.len > 64)
        return -EINVAL;
    int size = wire_size(&f);
    memcpy(f.data, in->data, (size_t)(size - CANIO_HEADER));
    int64_t end = timeout_ns > 0 ? mono_ns() + timeout_ns : 0;
    int result = 0;
    pthread_mutex_lock(&b->tx_lock);
    rescan(b);
    f.stamp_ns = real_ns();  /* as late as can be: the time the frame goes on the bus */
    if (b->own) {
        f.lost = 0;
        own_push(b, &f);
    }
    for (int i = 0; i < b->n_peers; i++) {
        hb_peer *p = &b->peers[i];
        for (;;) {
            f.lost = p->pending_lost > 0xFFFF ? 0xFFFF : (uint16_t)p->pending_lost;
            ssize_t n = send(p->fd, &f, (size_t)size, MSG_DONTWAIT | MSG_NOSIGNAL);
            if (n == size) {
                p->pending_lost -= f.lost;
                p->stalled = 0;
                break;
            }
            int e = n < 0 ? errno : EMSGSIZE;
            if (e == EINTR)
                continue;
            if (e == EAGAIN || e == ENOBUFS) {
                int wait = timeout_ns != 0 && !(soft && p->stalled);
                int64_t left = timeout_ns < 0 ? -1 : end - mono_ns();
                if (wait && (timeout_ns < 0 || left > 0)) {
                    struct pollfd pf = {.fd = p->fd, .events = POLLOUT};
                    struct timespec ts = {.tv_sec = left / 1000000000, .tv_nsec = left % 1000000000};
                    int r = ppoll(&pf, 1, left < 0 ? NULL : &ts, NULL);
                    if (r > 0 && (pf.revents & (POLLERR | POLLHUP))) {
                        drop_peer(b, i--);
                        goto next;
                    }
                    if (r != 0)
                        continue;  /* room (or a signal): try again */
                }
                if (wait) {
                    p->stalled = 1;
                    if (!soft)
                        result = 2;
                }
                p->pending_lost++;
                p->lost++;
                b->send_lost++;
                if (!result)
                    result = 1;
                break;
            }
            if (e == EPIPE || e == ECONNRESET || e == ENOTCONN || e == ECONNREFUSED) {
                drop_peer(b, i--);  /* the peer is gone */
                goto next;
            }
            pthread_mutex_unlock(&b->tx_lock);
            return -e;
        }
    next:;
    }
    b->sent++;
    pthread_mutex_unlock(&b->tx_lock);
    return result;
}

/* Peers and their loss counts, for the Python side: fills up to `max` names (HB_NAME bytes
 * each) and counts; returns how many peers there are. */
int hb_peers(hb_bus *b, char *names, uint64_t *lost, int max)
{
    pthread_mutex_lock(&b->tx_lock);
    b->rescan_now = 1;
    rescan(b);
    int n = b->n_peers;
    for (int i = 0; i < n && i < max; i++) {
        memcpy(names + i * HB_NAME, b->peers[i].name, HB_NAME);
        lost[i] = b->peers[i].lost;
    }
    pthread_mutex_unlock(&b->tx_lock);
    return n;
}

/* -- receiving --------------------------------------------------------------------------------- */

int hb_set_filters(hb_bus *b, const uint32_t *ids, const uint32_t *masks, const int32_t *ext, int n)
{
    if (n > HB_MAX_FILTERS)
        return -E2BIG;
    pthread_mutex_lock(&b->rx_lock);
    for (int i = 0; i < n; i++)
        b->filters[i] = (hb_filter){ids[i], masks[i], ext[i]};
    b->n_filters = n;
    pthread_mutex_unlock(&b->rx_lock);
    return 0;
}

static int passes(const hb_bus *b, const canio_frame *f)
{
    if (!b->n_filters)
        return 1;
    int ext = (f->can_id & CANIO_EFF_FLAG) != 0;
    uint32_t id = f->can_id & (ext ? CANIO_EFF_MASK : CANIO_SFF_MASK);
    for (int i = 0; i < b->n_filters; i++) {
        const hb_filter *x = &b->filters[i];
        if ((x->ext < 0 || x->ext == ext) && ((x->id ^ id) & x->mask) == 0)
            return 1;
    }
    return 0;
}

static void close_conn(hb_bus *b, int i)
{
    epoll_ctl(b->ep_fd, EPOLL_CTL_DEL, b->conns[i]->fd, NULL);
    close(b->conns[i]->fd);
    free(b->conns[i]);
    b->conns[i] = b->conns[--b->n_conns];
}

/* Read what connection i has queued into its buffer (one recvmmsg), if the buffer is empty:
 * 1 it holds a frame, 0 none, -1 the connection closed (removed). */
static int fill(hb_bus *b, int i)
{
    hb_conn *c = b->conns[i];
    while (!c->n) {
        struct mmsghdr mm[HB_CONN_BUF];
        struct iovec iov[HB_CONN_BUF];
        for (int j = 0; j < HB_CONN_BUF; j++) {
            iov[j] = (struct iovec){.iov_base = &c->buf[j], .iov_len = sizeof c->buf[j]};
            mm[j].msg_hdr = (struct msghdr){.msg_iov = &iov[j], .msg_iovlen = 1};
        }
        int got = recvmmsg(c->fd, mm, HB_CONN_BUF, MSG_DONTWAIT, NULL);
        if (got < 0) {
            if (errno == EINTR)
                continue;
            if (errno == EAGAIN) {
                c->empty = 1;
                return 0;
            }
            close_conn(b, i);
            return -1;
        }
        if (got == 0) {  /* the sender closed it */
            close_conn(b, i);
            return -1;
        }
        c->empty = got < HB_CONN_BUF;
        int keep = 0, eof = 0;
        for (int j = 0; j < got; j++) {
            canio_frame *f = &c->buf[j];
            ssize_t n = mm[j].msg_len;
            if (n == 0) {  /* the sender closed it: recvmmsg fills the rest with empty reads */
                eof = 1;
                break;
            }
            int fd = (f->flags & CANIO_FD_FDF) != 0;
            int remote = (f->can_id & CANIO_RTR_FLAG) != 0;
            if ((mm[j].msg_hdr.msg_flags & MSG_TRUNC) || n < CANIO_HEADER
                || n != CANIO_HEADER + (remote ? 0 : f->len) || f->len > (fd ? 64 : 8)) {
                b->malformed++;
                continue;
            }
            b->lost += f->lost;  /* lost before this one, whether or not it passes */
            if ((fd && !b->fd_ok) || !passes(b, f))
                continue;
            if (keep != j)
                c->buf[keep] = *f;
            keep++;
        }
        c->head = 0;
        c->n = keep;
        if (eof && !keep) {
            close_conn(b, i);
            return -1;
        }
        if (eof)
            c->empty = 1;  /* the next read finds the end and closes it */
        if (!keep && c->empty)
            return 0;
    }
    return 1;
}

static void accept_all(hb_bus *b)
{
    while (b->n_conns < HB_MAX_CONNS) {
        int fd = accept4(b->listen_fd, NULL, NULL, SOCK_NONBLOCK | SOCK_CLOEXEC);
        if (fd < 0)
            return;
        hb_conn *c = calloc(1, sizeof *c);
        if (!c) {
            close(fd);
            return;
        }
        c->fd = fd;
        struct epoll_event ev = {.events = EPOLLIN};
        ev.data.fd = fd;
        epoll_ctl(b->ep_fd, EPOLL_CTL_ADD, fd, &ev);
        b->conns[b->n_conns++] = c;
        fill(b, b->n_conns - 1);  /* what was sent before it was accepted */
    }
}

static void drain_eventfd(int fd)
{
    uint64_t v;
    if (read(fd, &v, sizeof v) < 0) { /* nothing pending */ }
}

/* New connections accepted, the pending signal drained, and the buffer of each connection
 * that has frames queued filled: through epoll, or, with few connections, by reading each. */
static void poll_ready(hb_bus *b)
{
    if (b->n_conns <= HB_DIRECT) {
        int64_t now = mono_ns();
        if (now >= b->next_accept_ns || !b->n_conns) {
            /* asked first: an accept4() that finds no connection has made and freed a socket
             * file by the time it says EAGAIN, which costs several syscalls' time */
            b->next_accept_ns = now + HB_ACCEPT_NS;
            struct pollfd pf[2] = {{.fd = b->listen_fd, .events = POLLIN}, {.fd = b->pend_fd, .events = POLLIN}};
            if (poll(pf, 2, 0) > 0) {
                if (pf[0].revents)
                    accept_all(b);
                if (pf[1].revents)
                    drain_eventfd(b->pend_fd);
            }
        }
        for (int i = 0; i < b->n_conns; i++)
            if (!b->conns[i]->n && fill(b, i) < 0)
                i--;  /* closed: conns[i] is another one now */
        return;
    }
    struct epoll_event ev[HB_MAX_CONNS + 3];
    int n = epoll_wait(b->ep_fd, ev, HB_MAX_CONNS + 3, 0);
    for (int j = 0; j < n; j++) {
        int fd = ev[j].data.fd;
        if (fd == b->listen_fd) {
            accept_all(b);
        } else if (fd == b->pend_fd) {
            drain_eventfd(fd);
        } else if (fd != b->wake_fd) {
            for (int i = 0; i < b->n_conns; i++) {
                if (b->conns[i]->fd == fd) {
                    fill(b, i);
                    break;
                }
            }
        }
    }
}

/* The oldest frame read and not yet returned into *out: 1, or 0 when there is none. */
static int take(hb_bus *b, canio_frame *out)
{
    int best = -1;
    for (int i = 0; i < b->n_conns; i++) {
        hb_conn *c = b->conns[i];
        if (c->n && (best < 0 || c->buf[c->head].stamp_ns < b->conns[best]->buf[b->conns[best]->head].stamp_ns))
            best = i;
    }
    int from_own = 0;
    if (b->own) {
        pthread_mutex_lock(&b->own_lock);
        while (b->own_n && !passes(b, &b->own_q[b->own_head])) {
            b->own_head = (b->own_head + 1) % HB_OWN;
            b->own_n--;
        }
        if (b->own_n && (best < 0 || b->own_q[b->own_head].stamp_ns
                                    <= b->conns[best]->buf[b->conns[best]->head].stamp_ns)) {
            *out = b->own_q[b->own_head];
            b->own_head = (b->own_head + 1) % HB_OWN;
            b->own_n--;
            from_own = 1;
        }
        pthread_mutex_unlock(&b->own_lock);
    }
    if (!from_own) {
        if (best < 0)
            return 0;
        hb_conn *c = b->conns[best];
        *out = c->buf[c->head++];
        c->n--;
    }
    /* frames left in memory: keep the bus's fd readable for select() callers */
    int left = b->own_n > 0;
    for (int i = 0; i < b->n_conns && !left; i++)
        left = b->conns[i]->n > 0;
    if (left) {
        uint64_t one = 1;
        if (write(b->pend_fd, &one, sizeof one) < 0) { /* already signalled */ }
    }
    b->received++;
    return 1;
}

void hb_set_poll(hb_bus *b, int64_t poll_ns) { b->poll_ns = poll_ns; }

/* Whether every connection's last read found its queue empty (nothing is known to wait). */
static int all_empty(const hb_bus *b)
{
    for (int i = 0; i < b->n_conns; i++)
        if (b->conns[i]->n || !b->conns[i]->empty)
            return 0;
    return !b->own || !b->own_n;
}

/* Up to `max` frames into out[], oldest first: every frame queued once the first has come
 * (waiting up to timeout_ns for it, see canio_recv_fn; a wait first polls for poll_ns).
 * Returns how many, 0 none within the timeout, or -errno. */
int hb_recv_batch(hb_bus *b, canio_frame *out, int max, int64_t timeout_ns)
{
    if (b->closed)
        return -ESHUTDOWN;
    int64_t start = timeout_ns != 0 && b->poll_ns > 0 ? mono_ns() : 0;
    int64_t end = timeout_ns > 0 ? (start ? start : mono_ns()) + timeout_ns : 0;
    int64_t spin_end = start ? start + b->poll_ns : 0;
    pthread_mutex_lock(&b->rx_lock);
    int n = 0;
    for (;;) {
        poll_ready(b);
        while (n < max && take(b, &out[n]))
            n++;
        if (n == max || (n && all_empty(b)))
            break;
        if (n)
            continue;  /* more may be queued behind what one read took */
        if (timeout_ns == 0)
            break;
        if (b->closed) {
            n = -ESHUTDOWN;
            break;
        }
        if (spin_end) {
            int64_t now = mono_ns();
            if (now < spin_end && (!end || now < end))
                continue;  /* the poll window: no wake-up to pay for a frame that is microseconds away */
            spin_end = 0;
        }
        struct timespec ts, *tp = NULL;
        if (timeout_ns > 0) {
            int64_t left = end - mono_ns();
            if (left <= 0)
                break;
            ts.tv_sec = left / 1000000000;
            ts.tv_nsec = left % 1000000000;
            tp = &ts;
        }
        struct pollfd pf = {.fd = b->ep_fd, .events = POLLIN};
        if (ppoll(&pf, 1, tp, NULL) < 0 && errno != EINTR) {
            n = -errno;
            break;
        }
        b->next_accept_ns = 0;  /* woken: a new connection may be what woke it */
        if (b->closed) {
            n = -ESHUTDOWN;
            break;
        }
    }
    pthread_mutex_unlock(&b->rx_lock);
    return n;
}

/* One frame: see canio_recv_fn; a wait first polls for the bus's poll_ns. */
int hb_recv(hb_bus *b, canio_frame *out, int64_t timeout_ns) { return hb_recv_batch(b, out, 1, timeout_ns); }

/* Counters for the Python side: lost, malformed, received, sent, send_lost, own_lost. */
void hb_counts(hb_bus *b, uint64_t out[6])
{
    out[0] = b->lost;
    out[1] = b->malformed;
    out[2] = b->received;
    out[3] = b->sent;
    out[4] = b->send_lost;
    out[5] = b->own_lost;
}

/* Close every socket and remove this instance's socket file. Call once no thread is inside
 * hb_send or hb_recv (hb_wake first). */
void hb_close(hb_bus *b)
{
    b->closed = 1;
    pthread_mutex_lock(&b->tx_lock);
    for (int i = 0; i < b->n_peers; i++)
        close(b->peers[i].fd);
    b->n_peers = 0;
    pthread_mutex_unlock(&b->tx_lock);
    pthread_mutex_lock(&b->rx_lock);
    for (int i = 0; i < b->n_conns; i++) {
        close(b->conns[i]->fd);
        free(b->conns[i]);
    }
    b->n_conns = 0;
    unlinkat(b->dir_fd, b->name, 0);
    close(b->listen_fd);
    close(b->ep_fd);
    close(b->wake_fd);
    close(b->pend_fd);
    pthread_mutex_unlock(&b->rx_lock);
}

void hb_free(hb_bus *b)
{
    free(b->own_q);
    free(b);
}

/* canio entry points (canio.h) */
int hb_canio_send(void *ctx, const canio_frame *f, int64_t timeout_ns) { return hb_send(ctx, f, timeout_ns, 1); }
int hb_canio_recv(void *ctx, canio_frame *f, int64_t timeout_ns) { return hb_recv(ctx, f, timeout_ns); }
int hb_canio_recv_batch(void *ctx, canio_frame *f, int max, int64_t timeout_ns) { return hb_recv_batch(ctx, f, max, timeout_ns); }
