"""Timing helpers the benchmarks share: the children's CPU time, and the timer wrapper their
instrumented child processes run (``WRAP``, source text for ``exec``; it needs ``time`` imported
and a dict ``T`` in their scope)."""

import resource


def children_cpu() -> float:
    """User + system CPU seconds of this process's finished child processes."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


#: ``wrap(obj, name, label)``: time every call of ``obj.name`` into ``T[label] = [wall, cpu]``
WRAP = r"""
def wrap(obj, name, label):
    f = getattr(obj, name)
    def g(*a, **k):
        w, c = time.perf_counter(), time.process_time()
        try:
            return f(*a, **k)
        finally:
            v = T.setdefault(label, [0.0, 0.0])
            v[0] += time.perf_counter() - w
            v[1] += time.process_time() - c
    setattr(obj, name, g)
"""
