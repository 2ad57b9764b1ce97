//! The CPU backend: the fast path on machines without a GPU (the tests check it, as they do the
//! GPU kernels, against a plain f64 oracle).

#[cfg(target_arch = "x86_64")]
pub(crate) mod attention;
pub(crate) mod math;
#[cfg(target_arch = "x86_64")]
pub(crate) mod product;
#[cfg(target_arch = "x86_64")]
pub(crate) mod simd;
mod team;

use team::Chunks;

pub struct Cpu {
    threads: usize,
    matmul_parts: usize,
}

/// The cores this process may use: the CPU backend's thread count. Asked once: on Linux
/// `available_parallelism` reads the cgroup's CPU quota files, 49 us per call on the AMD EPYC,
/// and the reductions ask for every op.
pub(crate) fn cores() -> usize {
    static CORES: std::sync::OnceLock<usize> = std::sync::OnceLock::new();
    *CORES.get_or_init(|| std::thread::available_parallelism().map(|n| n.get()).unwrap_or(1))
}

impl Cpu {
    /// The backend on all cores, each matmul split into one part per core.
    pub(crate) fn new() -> Cpu {
        Cpu::with_matmul_parts(cores())
    }

    /// The backend on all cores, each large matmul split into (up to) `parts` parts. The worker
    /// team stays one thread per core, so a 2-core machine can run the splits a 64-core one makes.
    pub(crate) fn with_matmul_parts(parts: usize) -> Cpu {
        assert!((1..=team::MAX_PARTS).contains(&parts), "a matmul splits into 1 to {} parts, not {parts}", team::MAX_PARTS);
        Cpu { threads: cores(), matmul_parts: parts }
    }

    /// Threads of the worker team (with the calling thread).
    pub fn threads(&self) -> usize {
        self.threads
    }

    /// How many parts a large matmul is split into.
    pub fn matmul_parts(&self) -> usize {
        self.matmul_parts
    }

    pub fn describe(&self) -> String {
        format!("CPU: {} ({} threads)", cpu_model_name(), self.threads)
    }
}

/// The CPU's model name as lscpu prints it (from /proc/cpuinfo), else the architecture.
pub fn cpu_model_name() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| s.lines().find(|l| l.starts_with("model name")).map(|l| l.split(':').nth(1).unwrap_or("").trim().to_string()))
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// Below this many output values an op runs on the calling thread alone.
pub(crate) const MIN_CHUNK: usize = 1 << 14;
/// The same for ops that spend about a nanosecond per value (layer norm's passes over each row,
/// the exp of SiLU, GELU and softmax): sampling one interaction, the layer norms over [122, 128]
/// ran single-threaded below [`MIN_CHUNK`].
pub(crate) const MIN_CHUNK_SLOW: usize = 1 << 12;

/// Runs `f(i)` for i in 0..parts on all cores.
pub(crate) fn parallel(parts: usize, f: impl Fn(usize) + Sync) {
    team::team().run(parts, &f);
}

/// Runs the units of `parts` parts on all cores: part p has `count(p)` units; its thread first
/// runs `start(p)` (e.g. normalising the rows its units read), then its units `unit(p, u)` from
/// the front, then takes the last units of parts still running from their back (see
/// [`team::Units`]); `finish(p)` runs once after all of part p's units, on whichever thread
/// ran its last. Each unit runs once, so the values do not depend on who ran it. (Only the
/// x86-64 kernels use it.)
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) fn parallel_units(parts: usize, count: impl Fn(usize) -> usize + Sync, start: impl Fn(usize) + Sync, unit: impl Fn(usize, usize) + Sync, finish: impl Fn(usize) + Sync) {
    let units = team::Units::new(parts);
    let run = |p: usize, u: usize| {
        unit(p, u);
        if units.finish(p, count(p)) {
            finish(p);
        }
    };
    parallel(parts, |t| {
        start(t);
        let n = count(t);
        if n == 0 {
            finish(t);
            return;
        }
        units.open(t, n);
        while let Some(u) = units.take_front(t) {
            run(t, u);
        }
        for p in (1..parts).map(|i| (t + i) % parts) {
            while let Some(u) = units.take_back(p) {
                run(p, u);
            }
        }
    });
}

/// Runs `f(i, chunk_i)` over `out` cut into chunks of `chunk` values, in parallel.
pub(crate) fn for_chunks(out: &mut [f32], chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let c = Chunks::new(out, chunk);
    // Safety: part i takes chunk i only.
    parallel(c.count(), |i| f(i, unsafe { c.take(i) }));
}

/// [`for_chunks`] over two outputs cut into chunks at the same indices: part i gets chunk i
/// of each, an empty one past an output's end (e.g. no query rows but some key rows).
pub(crate) fn for_chunks2(a: &mut [f32], ca: usize, b: &mut [f32], cb: usize, f: impl Fn(usize, &mut [f32], &mut [f32]) + Sync) {
    let (a, b) = (Chunks::new(a, ca), Chunks::new(b, cb));
    // Safety: part i takes chunk i of each only.
    parallel(a.count().max(b.count()), |i| f(i, unsafe { a.take(i) }, unsafe { b.take(i) }));
}

/// [`for_chunks2`] over three outputs.
pub(crate) fn for_chunks3(a: &mut [f32], ca: usize, b: &mut [f32], cb: usize, c: &mut [f32], cc: usize, f: impl Fn(usize, &mut [f32], &mut [f32], &mut [f32]) + Sync) {
    let (a, b, c) = (Chunks::new(a, ca), Chunks::new(b, cb), Chunks::new(c, cc));
    // Safety: part i takes chunk i of each only.
    parallel(a.count().max(b.count()).max(c.count()), |i| f(i, unsafe { a.take(i) }, unsafe { b.take(i) }, unsafe { c.take(i) }));
}

/// Runs `f(first_unit, chunk)` over `out` cut into chunks of whole units (rows of `unit`
/// values), in parallel when there are more than `min_chunk` values ([`MIN_CHUNK`] or
/// [`MIN_CHUNK_SLOW`]): one run of units per core, so that each core keeps the rows it had
/// (see [`units_per_core`]).
pub(crate) fn par_units(out: &mut [f32], unit: usize, min_chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    let unit = unit.max(1);
    if out.len() <= min_chunk.div_ceil(unit).max(1) * unit {
        f(0, out);
        return;
    }
    let per = units_per_core(out.len() / unit);
    for_chunks(out, per * unit, |c, chunk| f(c * per, chunk));
}

/// Units (rows, sequences) per part when `units` are split over the cores in one run each:
/// part i runs on thread i (`team`), so consecutive ops split alike leave each row on the core
/// that wrote it.
pub(crate) fn units_per_core(units: usize) -> usize {
    units.div_ceil(cores()).max(1)
}

/// 2 with AVX-512, 1 with AVX2 and FMA, 0 otherwise.
#[cfg(target_arch = "x86_64")]
pub(crate) fn simd_level() -> u8 {
    static LEVEL: std::sync::OnceLock<u8> = std::sync::OnceLock::new();
    *LEVEL.get_or_init(|| {
        if is_x86_feature_detected!("avx512f") {
            2
        } else if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            1
        } else {
            0
        }
    })
}

/// Defines a function whose body is compiled three times — for AVX-512, for AVX2 with FMA and
/// for baseline x86-64 — and runs the widest this CPU has, so that its loops vectorise to that
/// width while the build still runs anywhere. The body is repeated textually because a closure
/// called from a `#[target_feature]` function is not reliably inlined into it.
macro_rules! vectorised {
    ($(#[$m:meta])* $vis:vis fn $name:ident($($arg:ident: $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$m])* $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f,avx2,fma")]
                unsafe fn wide($($arg: $ty),*) $(-> $ret)? {
                    #[allow(unused_imports)]
                    use $crate::cpu::math::fused as math;
                    $body
                }
                #[target_feature(enable = "avx2,fma")]
                unsafe fn mid($($arg: $ty),*) $(-> $ret)? {
                    #[allow(unused_imports)]
                    use $crate::cpu::math::fused as math;
                    $body
                }
                // Safety: each path runs only where its features were detected.
                match $crate::cpu::simd_level() {
                    2 => return unsafe { wide($($arg),*) },
                    1 => return unsafe { mid($($arg),*) },
                    _ => {}
                }
            }
            #[allow(unused_imports)]
            use $crate::cpu::math::plain as math;
            $body
        }
    };
}
pub(crate) use vectorised;

/// Σ a·b in f32 over 16 running sums, so that the loop vectorises (a single running sum is a
/// serial dependency the compiler may not reorder).
#[inline(always)]
pub(crate) fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let (ca, cb) = (a.chunks_exact(16), b.chunks_exact(16));
    let (ra, rb) = (ca.remainder(), cb.remainder());
    for (x, y) in ca.zip(cb) {
        for i in 0..16 {
            acc[i] += x[i] * y[i];
        }
    }
    let tail: f32 = ra.iter().zip(rb).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// Σ (a - mean)² in f32 over 16 running sums (see [`dot`]).
#[inline(always)]
pub(crate) fn sum_sq_dev(a: &[f32], mean: f32) -> f32 {
    let mut acc = [0f32; 16];
    let c = a.chunks_exact(16);
    let tail: f32 = c.remainder().iter().map(|&x| (x - mean) * (x - mean)).sum();
    for x in c {
        for i in 0..16 {
            acc[i] += (x[i] - mean) * (x[i] - mean);
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// The largest value (f32::MIN for none) over 16 running maxima (see [`dot`]); written as a
/// comparison because `f32::max`'s NaN rule keeps the loop scalar.
#[inline(always)]
pub(crate) fn max(a: &[f32]) -> f32 {
    let mut acc = [f32::MIN; 16];
    let c = a.chunks_exact(16);
    let tail = c.remainder().iter().fold(f32::MIN, |m, &x| if x > m { x } else { m });
    for x in c {
        for i in 0..16 {
            acc[i] = if x[i] > acc[i] { x[i] } else { acc[i] };
        }
    }
    acc.iter().fold(tail, |m, &x| if x > m { x } else { m })
}

/// Σ a in f32 over 16 running sums (see [`dot`]).
#[inline(always)]
pub(crate) fn sum(a: &[f32]) -> f32 {
    let mut acc = [0f32; 16];
    let c = a.chunks_exact(16);
    let tail: f32 = c.remainder().iter().sum();
    for x in c {
        for i in 0..16 {
            acc[i] += x[i];
        }
    }
    acc.iter().sum::<f32>() + tail
}

/// [`par_units`] over two outputs cut at the same units: `a` in rows of `unit_a` values and `b`
/// in rows of `unit_b` (e.g. normalised rows and their statistics).
pub(crate) fn par_units2(a: &mut [f32], unit_a: usize, b: &mut [f32], unit_b: usize, min_chunk: usize, f: impl Fn(usize, &mut [f32], &mut [f32]) + Sync) {
    let (unit_a, unit_b) = (unit_a.max(1), unit_b.max(1));
    if a.len() <= min_chunk.div_ceil(unit_a).max(1) * unit_a {
        f(0, a, b);
        return;
    }
    let per = units_per_core(a.len() / unit_a);
    for_chunks2(a, per * unit_a, b, per * unit_b, |c, x, y| f(c * per, x, y));
}

/// Recycled CPU tensor storage: a step frees and allocates the same sizes again, and taking a
/// freed vector skips the allocator's zeroing and the page faults of fresh memory.
///
/// Each thread first takes from the last few vectors it gave back itself: through one shared
/// list alone, the scratch a core had just written went, last in first out, to the other core
/// in the next op, whose writes then pulled each of its lines across (sampling one
/// interaction, the per-thread lists took 0.965-0.985 of the time, `--ab`; README "Speed on a
/// CPU").
pub(crate) mod pool {
    use std::cell::RefCell;
    use std::collections::HashMap;
    use std::sync::Mutex;

    /// Vectors below this many values go back to the allocator (cheap to get anew).
    const MIN_LEN: usize = 4096;
    /// At most this many bytes are kept for reuse in the shared list.
    const MAX_BYTES: usize = 2 << 30;
    /// Vectors each thread keeps for itself (the most recently given; older ones go to the
    /// shared list): a sub-layer's scratch takes at most three sizes.
    const OWN: usize = 8;

    struct Pool {
        free: HashMap<usize, Vec<Vec<f32>>>,
        bytes: usize,
    }

    static POOL: Mutex<Option<Pool>> = Mutex::new(None);

    thread_local! {
        static OWN_FREE: RefCell<Vec<Vec<f32>>> = const { RefCell::new(Vec::new()) };
    }

    /// A vector of `n` values with unspecified (stale) contents.
    pub(crate) fn take(n: usize) -> Vec<f32> {
        if n < MIN_LEN {
            return vec![0.0; n];
        }
        // (`try_with`: a tensor may be dropped while this thread's locals are being destroyed.)
        let own = OWN_FREE.try_with(|own| {
            let mut own = own.borrow_mut();
            own.iter().rposition(|v| v.len() == n).map(|i| own.remove(i))
        });
        if let Ok(Some(v)) = own {
            return v;
        }
        let mut guard = POOL.lock().unwrap();
        if let Some(v) = guard.as_mut().and_then(|p| {
            let v = p.free.get_mut(&n).and_then(|l| l.pop())?;
            p.bytes -= 4 * n;
            Some(v)
        }) {
            return v;
        }
        vec![0.0; n]
    }

    /// Returns storage for reuse.
    pub(crate) fn give(v: Vec<f32>) {
        let n = v.len();
        if n < MIN_LEN || v.capacity() != n {
            return;
        }
        let mut v = Some(v);
        let _ = OWN_FREE.try_with(|own| {
            let mut own = own.borrow_mut();
            own.push(v.take().unwrap());
            if own.len() > OWN {
                v = Some(own.remove(0));
            }
        });
        let Some(v) = v else { return };
        let n = v.len();
        let mut guard = POOL.lock().unwrap();
        let p = guard.get_or_insert_with(|| Pool { free: HashMap::new(), bytes: 0 });
        if p.bytes + 4 * n <= MAX_BYTES {
            p.bytes += 4 * n;
            p.free.entry(n).or_default().push(v);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Every unit runs once and each part's `finish` once, after all of its units; a thread done
    /// with its own part takes the slow part's last units (on two cores or more: on one, parts
    /// run in turn and there is nothing to take).
    #[test]
    fn parallel_units_runs_each_unit_once_and_the_free_thread_takes_the_slow_parts_units() {
        use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
        use std::sync::Mutex;
        let counts = [1, 24, 0];
        let runs: Vec<Vec<AtomicUsize>> = counts.iter().map(|&n| (0..n).map(|_| AtomicUsize::new(0)).collect()).collect();
        let ran_on: Vec<Mutex<Vec<std::thread::ThreadId>>> = counts.iter().map(|_| Mutex::new(Vec::new())).collect();
        let finished: Vec<AtomicUsize> = counts.iter().map(|_| AtomicUsize::new(0)).collect();
        let started = AtomicBool::new(false);
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(20);
        parallel_units(
            counts.len(),
            |p| counts[p],
            |_| {},
            |p, u| {
                runs[p][u].fetch_add(1, Ordering::SeqCst);
                ran_on[p].lock().unwrap().push(std::thread::current().id());
                if p == 1 {
                    // Part 1 is slow: 2 ms a unit.
                    started.store(true, Ordering::SeqCst);
                    std::thread::sleep(std::time::Duration::from_millis(2));
                } else if cores() >= 2 {
                    // Part 0's thread waits until part 1 runs on another, then takes its units.
                    while !started.load(Ordering::SeqCst) && std::time::Instant::now() < deadline {
                        std::thread::yield_now();
                    }
                }
            },
            |p| {
                assert!(runs[p].iter().all(|r| r.load(Ordering::SeqCst) == 1), "part {p} finished before all of its units ran");
                finished[p].fetch_add(1, Ordering::SeqCst);
            },
        );
        for (p, r) in runs.iter().enumerate() {
            assert!(r.iter().all(|r| r.load(Ordering::SeqCst) == 1), "part {p}: a unit ran other than once");
            assert_eq!(finished[p].load(Ordering::SeqCst), 1, "part {p} finished other than once");
        }
        if cores() >= 2 {
            let threads: std::collections::HashSet<_> = ran_on[1].lock().unwrap().iter().copied().collect();
            assert!(threads.len() >= 2, "the slow part's units all ran on its own thread");
        }
    }

    #[test]
    fn for_chunks2_and_3_write_every_output_when_the_first_is_empty() {
        // Stale contents (as from the pool) must all be overwritten.
        let (mut a, mut b, mut c) = (Vec::new(), vec![-1f32; 50_000], vec![-1f32; 7]);
        for_chunks2(&mut a, 4, &mut b, 10_000, |i, x, y| {
            assert!(x.is_empty());
            y.fill(i as f32);
        });
        assert!(b.iter().enumerate().all(|(j, &v)| v == (j / 10_000) as f32), "for_chunks2 left values unwritten");
        b.fill(-1.0);
        for_chunks3(&mut a, 0, &mut c, 2, &mut b, 20_000, |i, x, y, z| {
            assert!(x.is_empty());
            y.fill(i as f32);
            z.fill(i as f32);
        });
        assert_eq!(c, [0., 0., 1., 1., 2., 2., 3.]);
        assert!(b.iter().enumerate().all(|(j, &v)| v == (j / 20_000) as f32), "for_chunks3 left values unwritten");
    }

    #[test]
    fn a_vector_given_back_returns_to_the_thread_that_gave_it() {
        // A size no other test uses.
        let n = 4096 + 77;
        let mine = pool::take(n);
        let at = mine.as_ptr() as usize;
        pool::give(mine);
        // Another thread gives one of the same size later and takes it back (kept alive, so
        // that the allocator cannot hand out its address again).
        let (first, theirs) = std::thread::spawn(move || {
            let v = pool::take(n);
            let first = v.as_ptr() as usize;
            pool::give(v);
            (first, pool::take(n))
        })
        .join()
        .unwrap();
        assert_eq!(theirs.as_ptr() as usize, first, "the other thread did not get its own vector back");
        let back = pool::take(n);
        assert_eq!(back.as_ptr() as usize, at, "this thread did not get its own vector back");
    }
}
