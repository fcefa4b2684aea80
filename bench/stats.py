"""Order statistics shared by the comparison scripts in bench/."""


def median(v):
    v = sorted(v)
    return v[len(v) // 2]


def quantile(v, q):
    v = sorted(v)
    return v[min(len(v) - 1, int(q * len(v)))]
