"""The timer wrapper the benchmarks' instrumented child processes share (source text: the
children run it with ``exec``; it needs ``time`` imported and a dict ``T`` in their scope)."""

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
