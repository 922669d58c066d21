/*
 * mrhil UML ptrace xstate shim (LD_PRELOAD into the User-Mode Linux kernel process).
 *
 * Problem: UML 6.1 saves and restores a guest task's FPU state with
 * PTRACE_GETREGSET / PTRACE_SETREGSET (NT_X86_XSTATE) through a fixed-size
 * buffer (2696 bytes in Debian's 6.1um build, measured: legacy + header +
 * AVX + AVX-512 + PKRU).  On hosts with AMX the kernel's user xstate is
 * larger (11008 bytes here: TILECFG and 8 KiB of TILEDATA follow).
 * GETREGSET truncates quietly, but SETREGSET insists on the full size and
 * fails with EFAULT; UML then panics with
 * "userspace - ptrace set fp regs failed, errno = 14".
 *
 * Fix: keep a full-size copy of the xstate per (host pid, UML buffer).  UML
 * passes the same buffer (the guest thread's regs->fp, or its aux buffer)
 * to GET and SET, so the key identifies one guest thread inside one host
 * process.  On GET we fetch the full state into that copy and hand UML its
 * prefix; on SET we overlay UML's prefix (the registers UML manages, which
 * must win) onto the copy and always write the FULL size back, so the tail
 * UML does not know about is written back as it was read for that thread.
 * (Guest processes cannot enable AMX: arch_prctl(ARCH_REQ_XCOMP_PERM) fails
 * with EPERM under UML, measured, so that tail stays in its init state.)
 * A SET for a key never seen starts from the target's current full state.
 * We never fall back to the 512-byte FXSR format (that hangs the guest).
 * Where UML's buffer is already full size the shim passes every call through.
 *
 * UML issues these calls from its single kernel thread; the table has no lock.
 */
#define _GNU_SOURCE
#include <dlfcn.h>
#include <errno.h>
#include <stdarg.h>
#include <stddef.h>
#include <string.h>
#include <sys/mman.h>
#include <sys/ptrace.h>
#include <sys/types.h>
#include <sys/uio.h>

#ifndef NT_X86_XSTATE
#define NT_X86_XSTATE 0x202
#endif

#define SHIM_SLOTS 512
#define PROBE_BYTES (64 * 1024)

typedef long (*ptrace_fn)(int request, pid_t pid, void *addr, void *data);

struct slot {
    pid_t pid;
    const void *key;
    unsigned long stamp; /* 0 = free */
};

static ptrace_fn real_ptrace;
static size_t full_size;           /* kernel's NT_X86_XSTATE size; 0 = not probed yet */
static unsigned char *store;       /* SHIM_SLOTS * full_size bytes */
static struct slot slots[SHIM_SLOTS];
static unsigned long clock_now;

static long call_real(int request, pid_t pid, void *addr, void *data)
{
    if (real_ptrace == NULL) {
        real_ptrace = (ptrace_fn)dlsym(RTLD_NEXT, "ptrace");
        if (real_ptrace == NULL) {
            errno = ENOSYS;
            return -1;
        }
    }
    return real_ptrace(request, pid, addr, data);
}

/* Learn the full xstate size from the kernel once; returns 0 on success. */
static int probe(pid_t pid)
{
    void *scratch;
    struct iovec iov;
    long rc;
    int saved;

    if (full_size != 0)
        return 0;
    scratch = mmap(NULL, PROBE_BYTES, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (scratch == MAP_FAILED)
        return -1;
    iov.iov_base = scratch;
    iov.iov_len = PROBE_BYTES;
    rc = call_real(PTRACE_GETREGSET, pid, (void *)(long)NT_X86_XSTATE, &iov);
    saved = errno;
    munmap(scratch, PROBE_BYTES);
    errno = saved;
    if (rc < 0)
        return -1;
    full_size = iov.iov_len;
    return 0;
}

static unsigned char *slot_buf(size_t i)
{
    return store + i * full_size;
}

/* Find the copy for (pid, key); with create, reuse the least recently used slot. */
static long find_slot(pid_t pid, const void *key, int create)
{
    size_t i, victim = 0;
    unsigned long oldest = (unsigned long)-1;

    for (i = 0; i < SHIM_SLOTS; i++) {
        if (slots[i].stamp != 0 && slots[i].pid == pid && slots[i].key == key) {
            slots[i].stamp = ++clock_now;
            return (long)i;
        }
        if (slots[i].stamp < oldest) {
            oldest = slots[i].stamp;
            victim = i;
        }
    }
    if (!create)
        return -1;
    slots[victim].pid = pid;
    slots[victim].key = key;
    slots[victim].stamp = ++clock_now;
    return (long)victim;
}

static int ensure_store(void)
{
    void *p;

    if (store != NULL)
        return 0;
    p = mmap(NULL, SHIM_SLOTS * full_size, PROT_READ | PROT_WRITE, MAP_PRIVATE | MAP_ANONYMOUS, -1, 0);
    if (p == MAP_FAILED)
        return -1;
    store = p;
    return 0;
}

static long get_full(pid_t pid, unsigned char *buf)
{
    struct iovec full = {buf, full_size};
    long rc = call_real(PTRACE_GETREGSET, pid, (void *)(long)NT_X86_XSTATE, &full);

    if (rc == 0 && full.iov_len != full_size) {
        errno = EIO; /* the kernel changed its mind about the size: refuse to guess */
        return -1;
    }
    return rc;
}

static long shim_get(pid_t pid, struct iovec *iov)
{
    long i;
    size_t n;

    i = find_slot(pid, iov->iov_base, 1);
    if (get_full(pid, slot_buf((size_t)i)) < 0) {
        slots[i].stamp = 0;
        return -1;
    }
    n = iov->iov_len < full_size ? iov->iov_len : full_size;
    memcpy(iov->iov_base, slot_buf((size_t)i), n);
    iov->iov_len = n;
    return 0;
}

static long shim_set(pid_t pid, struct iovec *iov)
{
    long i;
    struct iovec full;

    i = find_slot(pid, iov->iov_base, 0);
    if (i < 0) {
        i = find_slot(pid, iov->iov_base, 1);
        if (get_full(pid, slot_buf((size_t)i)) < 0) {
            slots[i].stamp = 0;
            return -1;
        }
    }
    memcpy(slot_buf((size_t)i), iov->iov_base, iov->iov_len);
    full.iov_base = slot_buf((size_t)i);
    full.iov_len = full_size;
    return call_real(PTRACE_SETREGSET, pid, (void *)(long)NT_X86_XSTATE, &full);
}

long ptrace(enum __ptrace_request request, ...)
{
    va_list ap;
    pid_t pid;
    void *addr;
    void *data;
    struct iovec *iov;

    va_start(ap, request);
    pid = va_arg(ap, pid_t);
    addr = va_arg(ap, void *);
    data = va_arg(ap, void *);
    va_end(ap);

    if ((request == PTRACE_GETREGSET || request == PTRACE_SETREGSET) && (long)addr == NT_X86_XSTATE
        && data != NULL) {
        iov = (struct iovec *)data;
        if (probe(pid) == 0 && iov->iov_len < full_size && ensure_store() == 0) {
            if (request == PTRACE_GETREGSET)
                return shim_get(pid, iov);
            return shim_set(pid, iov);
        }
    }
    return call_real((int)request, pid, addr, data);
}
