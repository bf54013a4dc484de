// Fixed-size ring buffers for the live plots: append is O(1), no allocation per sample.

export class Ring {
  /** @param {number} capacity  @param {string[]} names  column names */
  constructor(capacity, names) {
    this.capacity = capacity;
    this.names = names;
    this.buf = Object.fromEntries(names.map((n) => [n, new Float64Array(capacity).fill(NaN)]));
    // uPlot wants gaps as null, so the ordered views are plain arrays (reused).
    this.out = Object.fromEntries(names.map((n) => [n, new Array(capacity).fill(null)]));
    this.head = 0; // next write index
    this.count = 0;
    this.total = 0; // samples ever appended
    this.lastT = -Infinity;
  }

  clear() {
    for (const n of this.names) this.buf[n].fill(NaN);
    this.head = 0; this.count = 0; this.lastT = -Infinity;
  }

  /** Append one sample (a {name: number} object); names not given are NaN. */
  push(sample) {
    const i = this.head;
    for (const n of this.names) {
      const v = sample[n];
      this.buf[n][i] = typeof v === "number" ? v : NaN;
    }
    this.head = (i + 1) % this.capacity;
    if (this.count < this.capacity) this.count++;
    this.total++;
    if (typeof sample.t === "number") this.lastT = sample.t;
  }

  /** Ordered arrays (oldest first, NaN -> null) of the stored samples, reused per call. */
  view(names = this.names) {
    const n = this.count, cap = this.capacity, start = (this.head - n + cap) % cap;
    const res = [];
    for (const name of names) {
      const src = this.buf[name], dst = this.out[name];
      dst.length = n;
      for (let k = 0; k < n; k++) {
        const v = src[(start + k) % cap];
        dst[k] = Number.isNaN(v) ? null : v;
      }
      res.push(dst);
    }
    return res;
  }

  /** True if column ``name`` holds at least one number. */
  has(name) {
    const b = this.buf[name];
    for (let k = 0; k < this.count; k++) if (!Number.isNaN(b[k])) return true;
    return false;
  }
}
