//! The CPU backend's worker threads: one per further core, running the parts of one parallel
//! op at a time with the calling thread.
//!
//! A training step is hundreds of short parallel ops with serial work between them. Workers
//! that sleep between ops must be woken each time, which on a virtual machine costs up to a
//! fraction of a millisecond (measured: a 0.4 ms matmul took 0.75 ms after 1 ms of idleness);
//! so, as OpenMP runtimes do, workers spin for a while after each op before they sleep
//! (`DUET_CPU_SPIN_US` microseconds, 5000 by default; 0 makes them sleep at once). Spinning
//! threads yield now and then, so that on a machine with more runnable threads than cores
//! they give the core to whoever needs it.

use std::cell::UnsafeCell;
use std::marker::PhantomData;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// How long an idle worker spins before it sleeps, unless `DUET_CPU_SPIN_US` says otherwise.
const DEFAULT_SPIN: Duration = Duration::from_millis(5);
/// Busy-wait rounds between two checks of the clock (and yields) while spinning.
const SPIN_ROUNDS: u32 = 1024;

/// The spin time `DUET_CPU_SPIN_US` asks for (microseconds), or the default.
fn spin_from_env() -> Duration {
    match std::env::var("DUET_CPU_SPIN_US") {
        Ok(v) => match v.trim().parse::<u64>() {
            Ok(us) => Duration::from_micros(us),
            Err(_) => {
                eprintln!("DUET_CPU_SPIN_US={v:?} is not a number of microseconds; using {} us", DEFAULT_SPIN.as_micros());
                DEFAULT_SPIN
            }
        },
        Err(_) => DEFAULT_SPIN,
    }
}

type Job = *const (dyn Fn(usize) + Sync);

/// The current job's claim word: epoch (24 bits), part count (20 bits), next part (20 bits).
/// One word, so that a worker's claim can never mix two jobs.
const PART_BITS: u32 = 20;
const PART_MASK: u64 = (1 << PART_BITS) - 1;
/// `next` of a job with a part per thread at most, part i on thread i (the caller 0, worker w
/// w + 1) unless the caller takes it first (`Shared::taken`), so that an op's rows stay on the
/// core that wrote them in the op before: on the AMD EPYC with AVX-512, reading rows another
/// core had just written made attention after its product 1.3x slower on two cores than alone,
/// and pinned parts took 0.81-0.99x the time of claimed ones sampling 16 interactions,
/// depending on the hour (README "Sampling"). No part can be claimed past it.
const PINNED: usize = PART_MASK as usize;
pub(crate) const MAX_PARTS: usize = PINNED - 1;
/// A pinned job's `taken` word: its epoch above bit 40, a bit per part below (so pinned jobs
/// have at most 40 parts).
const TAKEN_BITS: u32 = 40;

/// A value alone on its pair of cache lines (the adjacent-line prefetcher pulls lines in pairs).
#[repr(align(128))]
struct Padded<T>(T);

impl<T> std::ops::Deref for Padded<T> {
    type Target = T;
    fn deref(&self) -> &T {
        &self.0
    }
}

/// The claim word and the count of finished parts have lines of their own: the caller writes
/// the ticket and spins on `done` while the worker claims parts and counts them done, and on
/// one shared line each of those accesses pulled it across cores (an empty two-part job took
/// 1.26 us, 0.52 us apart, on the AMD EPYC; README "Sampling").
struct Shared {
    ticket: Padded<AtomicU64>,
    /// Parts of the current job that have finished.
    done: Padded<AtomicUsize>,
    /// The parts of the current pinned job that a thread has taken (see [`TAKEN_BITS`]): a
    /// worker runs its part only if it takes it first, and the caller, its own part done, takes
    /// and runs any still left, so that a worker the host has not scheduled costs the job no
    /// more than the caller running that part itself. Tagged with the epoch so that a worker
    /// still holding an older job's ticket cannot take a part of this one.
    taken: Padded<AtomicU64>,
    /// Written by the caller before it publishes a ticket; read by a worker only after it
    /// claimed a part of that ticket or found one pinned to it (the caller then waits for that
    /// part).
    job: UnsafeCell<Option<Job>>,
    panicked: AtomicBool,
    sleepers: Mutex<usize>,
    wake: Condvar,
    /// Set (under `sleepers`) while the caller sleeps until the current job's last part ends.
    caller_asleep: AtomicBool,
    finished: Condvar,
    spin: Duration,
}

// Safety: `job` is only written while no worker can be running a part (see above).
unsafe impl Sync for Shared {}
unsafe impl Send for Shared {}

pub(crate) struct Team {
    shared: Arc<Shared>,
    /// Held by the thread whose job the team runs; others run their parts inline.
    busy: Mutex<()>,
    workers: usize,
}

fn ticket(epoch: u64, parts: usize, next: usize) -> u64 {
    (epoch << (2 * PART_BITS)) | ((parts as u64) << PART_BITS) | next as u64
}

fn fields(t: u64) -> (u64, usize, usize) {
    (t >> (2 * PART_BITS), ((t >> PART_BITS) & PART_MASK) as usize, (t & PART_MASK) as usize)
}

impl Shared {
    /// Claims and runs parts of the job of `epoch` until none is left.
    fn work(&self, epoch: u64) {
        loop {
            let t = self.ticket.load(Ordering::Acquire);
            let (e, parts, next) = fields(t);
            if e != epoch || next >= parts {
                return;
            }
            if self.ticket.compare_exchange_weak(t, t + 1, Ordering::AcqRel, Ordering::Relaxed).is_err() {
                continue;
            }
            // Safety: the part is claimed, so the caller is still waiting on this job.
            unsafe { self.run_part(next, parts) };
        }
    }

    /// Takes part `i` of the pinned job of `epoch` for this thread, unless another thread has
    /// (or that job is over).
    fn take(&self, epoch: u64, i: usize) -> bool {
        let mut t = self.taken.load(Ordering::Acquire);
        loop {
            if t >> TAKEN_BITS != epoch || t & (1 << i) != 0 {
                return false;
            }
            match self.taken.compare_exchange_weak(t, t | (1 << i), Ordering::AcqRel, Ordering::Acquire) {
                Ok(_) => return true,
                Err(now) => t = now,
            }
        }
    }

    /// Runs part `i` of the current job of `parts` parts and counts it done (a panicking part
    /// is caught, so that the caller always waits for every part before its job goes away).
    ///
    /// Safety: the part must be this thread's (claimed, or taken) and not yet done.
    unsafe fn run_part(&self, i: usize, parts: usize) {
        let job = unsafe { (*self.job.get()).unwrap() };
        let ok = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| unsafe { (*job)(i) })).is_ok();
        if !ok {
            self.panicked.store(true, Ordering::Relaxed);
        }
        // SeqCst with the caller's `caller_asleep` store and `done` load: either it sees this
        // part done, or this sees it asleep and wakes it (taking the lock it waits under).
        if self.done.fetch_add(1, Ordering::SeqCst) + 1 == parts && self.caller_asleep.load(Ordering::SeqCst) {
            let _sleepers = self.sleepers.lock().unwrap();
            self.finished.notify_one();
        }
    }

    /// The caller's wait for the parts still running on workers: they usually end within
    /// microseconds, so spin (yielding now and then) for the team's spin time, then sleep until
    /// the last part wakes it.
    fn wait_done(&self, parts: usize) {
        let start = Instant::now();
        let mut spins = 0u32;
        while self.done.load(Ordering::Acquire) < parts {
            spins += 1;
            if !spins.is_multiple_of(SPIN_ROUNDS) {
                std::hint::spin_loop();
            } else if start.elapsed() < self.spin {
                std::thread::yield_now();
            } else {
                let mut sleepers = self.sleepers.lock().unwrap();
                self.caller_asleep.store(true, Ordering::SeqCst);
                while self.done.load(Ordering::SeqCst) < parts {
                    sleepers = self.finished.wait(sleepers).unwrap();
                }
                self.caller_asleep.store(false, Ordering::Relaxed);
                return;
            }
        }
    }

    /// Worker `index`'s loop (thread index + 1 of the team).
    fn worker(&self, index: usize) {
        let mut seen = 0;
        loop {
            let start = Instant::now();
            let mut spins = 0u32;
            let (epoch, parts, next) = loop {
                let t = fields(self.ticket.load(Ordering::Acquire));
                if t.0 != seen {
                    break t;
                }
                spins += 1;
                if !spins.is_multiple_of(SPIN_ROUNDS) {
                    std::hint::spin_loop();
                } else if start.elapsed() < self.spin {
                    std::thread::yield_now();
                } else {
                    let mut sleepers = self.sleepers.lock().unwrap();
                    *sleepers += 1;
                    while fields(self.ticket.load(Ordering::Acquire)).0 == seen {
                        sleepers = self.wake.wait(sleepers).unwrap();
                    }
                    *sleepers -= 1;
                }
            };
            seen = epoch;
            if next == PINNED {
                if index + 1 < parts && self.take(epoch, index + 1) {
                    // Safety: this thread took the part, and the caller waits for it.
                    unsafe { self.run_part(index + 1, parts) };
                }
            } else {
                self.work(epoch);
            }
        }
    }
}

impl Team {
    /// A team of `threads` threads (the caller and `threads - 1` workers) that spin for `spin`
    /// before they sleep.
    fn new(threads: usize, spin: Duration) -> Team {
        let shared = Arc::new(Shared {
            ticket: Padded(AtomicU64::new(0)),
            done: Padded(AtomicUsize::new(0)),
            taken: Padded(AtomicU64::new(0)),
            job: UnsafeCell::new(None),
            panicked: AtomicBool::new(false),
            sleepers: Mutex::new(0),
            wake: Condvar::new(),
            caller_asleep: AtomicBool::new(false),
            finished: Condvar::new(),
            spin,
        });
        let workers = threads.saturating_sub(1);
        for i in 0..workers {
            let s = shared.clone();
            std::thread::Builder::new().name(format!("duet-cpu-{i}")).spawn(move || s.worker(i)).expect("cannot start a CPU worker thread");
        }
        Team { shared, busy: Mutex::new(()), workers }
    }

    /// Runs `f(0..parts)` over the workers and the calling thread, returning when all are done:
    /// with at most one part per thread, part i on thread i, or on the caller where its own part
    /// ended before that thread took part i; with more, claimed by whoever is free. A call made while the team is busy (from inside a part, or from another thread)
    /// runs its parts on the calling thread.
    pub(crate) fn run(&self, parts: usize, f: &(dyn Fn(usize) + Sync)) {
        assert!(parts <= MAX_PARTS, "{parts} parallel parts");
        let guard = match self.busy.try_lock() {
            Ok(g) if parts > 1 && self.workers > 0 => g,
            _ => {
                (0..parts).for_each(f);
                return;
            }
        };
        let s = &*self.shared;
        let epoch = (fields(s.ticket.load(Ordering::Relaxed)).0 + 1) & ((1 << 24) - 1);
        // Safety: no part of an earlier job is running (each run waits for all of its parts),
        // and the pointer is only used until this call returns.
        unsafe { *s.job.get() = Some(std::mem::transmute::<&(dyn Fn(usize) + Sync), Job>(f)) };
        s.done.store(0, Ordering::Relaxed);
        let pinned = parts <= self.workers + 1 && parts <= TAKEN_BITS as usize;
        if pinned {
            // Part 0 is the caller's.
            s.taken.store(epoch << TAKEN_BITS | 1, Ordering::Relaxed);
        }
        s.ticket.store(ticket(epoch, parts, if pinned { PINNED } else { 0 }), Ordering::Release);
        if *s.sleepers.lock().unwrap() > 0 {
            s.wake.notify_all();
        }
        if pinned {
            // Safety: part 0 of a pinned job is the caller's, and so is any part it takes.
            unsafe { s.run_part(0, parts) };
            for i in 1..parts {
                if s.take(epoch, i) {
                    unsafe { s.run_part(i, parts) };
                }
            }
        } else {
            s.work(epoch);
        }
        s.wait_done(parts);
        drop(guard);
        if s.panicked.swap(false, Ordering::Relaxed) {
            panic!("a CPU worker panicked running a parallel op");
        }
    }
}

/// The units of work of a job's parts (panels of a product's columns, runs of batch entries):
/// each part's own thread takes them from the front, and a thread done with its own part takes
/// the last ones of the others from the back. On these shared machines one core at times ran
/// 20-30% slower than the other for seconds, and with fixed halves the faster one then waited
/// (a quarter of a sampling run's time in the worst run measured; README "Sampling").
#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
pub(crate) struct Units {
    /// Per part: the next unit from the front (high half) and the end of those left (low half);
    /// (0, 0), nothing to take, until its owner opens it.
    ranges: Vec<Padded<AtomicU64>>,
    /// Per part: units finished.
    finished: Vec<Padded<AtomicUsize>>,
}

#[cfg_attr(not(target_arch = "x86_64"), allow(dead_code))]
impl Units {
    pub(crate) fn new(parts: usize) -> Units {
        Units { ranges: (0..parts).map(|_| Padded(AtomicU64::new(0))).collect(), finished: (0..parts).map(|_| Padded(AtomicUsize::new(0))).collect() }
    }

    /// Makes part `part`'s `count` units takeable (after what they read is written: Release).
    pub(crate) fn open(&self, part: usize, count: usize) {
        self.ranges[part].store(count as u64, Ordering::Release);
    }

    fn take(&self, part: usize, front: bool) -> Option<usize> {
        let mut r = self.ranges[part].load(Ordering::Acquire);
        loop {
            let (next, end) = (r >> 32, r & 0xffff_ffff);
            if next >= end {
                return None;
            }
            let (taken, after) = if front { (next, r + (1 << 32)) } else { (end - 1, r - 1) };
            match self.ranges[part].compare_exchange_weak(r, after, Ordering::AcqRel, Ordering::Acquire) {
                Ok(_) => return Some(taken as usize),
                Err(now) => r = now,
            }
        }
    }

    /// The next unit of `part` from the front (its owner's).
    pub(crate) fn take_front(&self, part: usize) -> Option<usize> {
        self.take(part, true)
    }

    /// The last unit left of `part` (another thread's).
    pub(crate) fn take_back(&self, part: usize) -> Option<usize> {
        self.take(part, false)
    }

    /// Counts a unit of `part` (of `count`) finished; true for the last, whose thread then sees
    /// every unit's writes (AcqRel).
    pub(crate) fn finish(&self, part: usize, count: usize) -> bool {
        self.finished[part].fetch_add(1, Ordering::AcqRel) + 1 == count
    }
}

/// The process's team, one thread per available core.
pub(crate) fn team() -> &'static Team {
    static TEAM: OnceLock<Team> = OnceLock::new();
    TEAM.get_or_init(|| Team::new(super::cores(), spin_from_env()))
}

/// A mutable slice cut into chunks of `chunk` values that parallel parts take one each.
pub(crate) struct Chunks<'a> {
    ptr: *mut f32,
    len: usize,
    chunk: usize,
    _slice: PhantomData<&'a mut [f32]>,
}

// Safety: parts take distinct chunks (see `take`).
unsafe impl Sync for Chunks<'_> {}

impl<'a> Chunks<'a> {
    pub(crate) fn new(s: &'a mut [f32], chunk: usize) -> Chunks<'a> {
        Chunks { ptr: s.as_mut_ptr(), len: s.len(), chunk: chunk.max(1), _slice: PhantomData }
    }

    pub(crate) fn count(&self) -> usize {
        self.len.div_ceil(self.chunk)
    }

    /// Chunk `i`.
    ///
    /// Safety: each chunk may be taken by one part only.
    #[allow(clippy::mut_from_ref)]
    pub(crate) unsafe fn take(&self, i: usize) -> &'a mut [f32] {
        let start = (i * self.chunk).min(self.len);
        let end = ((i + 1) * self.chunk).min(self.len);
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(start), end - start) }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_part_runs_once_also_nested_and_from_many_threads() {
        let team = Team::new(3, DEFAULT_SPIN);
        for parts in [0, 1, 2, 7, 1000] {
            let hits: Vec<AtomicUsize> = (0..parts).map(|_| AtomicUsize::new(0)).collect();
            team.run(parts, &|i| {
                hits[i].fetch_add(1, Ordering::Relaxed);
                // A nested op runs on the calling thread.
                let inner = AtomicUsize::new(0);
                team.run(3, &|_| {
                    inner.fetch_add(1, Ordering::Relaxed);
                });
                assert_eq!(inner.load(Ordering::Relaxed), 3);
            });
            assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1), "{parts} parts");
        }
        std::thread::scope(|s| {
            for _ in 0..4 {
                s.spawn(|| {
                    for _ in 0..200 {
                        let n = AtomicUsize::new(0);
                        team.run(5, &|_| {
                            n.fetch_add(1, Ordering::Relaxed);
                        });
                        assert_eq!(n.load(Ordering::Relaxed), 5);
                    }
                });
            }
        });
    }

    /// Polls `ok` until it holds, failing after 20 s.
    fn wait_for(what: &str, ok: impl Fn() -> bool) {
        let deadline = Instant::now() + Duration::from_secs(20);
        while !ok() {
            assert!(Instant::now() < deadline, "timed out waiting until {what}");
            std::thread::yield_now();
        }
    }

    #[test]
    fn sleeping_workers_wake_for_the_next_job_and_a_sleeping_caller_is_woken() {
        let team = Team::new(3, Duration::from_micros(200));
        let s = &*team.shared;
        // A lost wake-up would hang the caller: end the process instead of the test run.
        let finished = Arc::new(AtomicBool::new(false));
        let watchdog = finished.clone();
        std::thread::spawn(move || {
            std::thread::sleep(Duration::from_secs(60));
            if !watchdog.load(Ordering::Relaxed) {
                eprintln!("the team's sleep/wake test hung");
                std::process::exit(101);
            }
        });
        let caller = std::thread::current().id();
        for round in 0..3 {
            wait_for("both workers sleep", || *s.sleepers.lock().unwrap() == 2);
            let (running, out) = (AtomicUsize::new(0), [0, 1, 2].map(|_| AtomicUsize::new(0)));
            team.run(3, &|i| {
                // All three parts run at once, so two of them ran on the woken workers.
                running.fetch_add(1, Ordering::SeqCst);
                wait_for("all three threads run a part", || running.load(Ordering::SeqCst) == 3);
                // The workers' parts outlast the caller's spin: it must sleep, and the last
                // part must wake it.
                if std::thread::current().id() != caller {
                    wait_for("the caller sleeps", || s.caller_asleep.load(Ordering::SeqCst));
                }
                out[i].store(100 * round + i, Ordering::Relaxed);
            });
            assert_eq!(out.map(|o| o.into_inner()), [0, 1, 2].map(|i| 100 * round + i), "round {round}");
            assert!(!s.caller_asleep.load(Ordering::SeqCst));
        }
        finished.store(true, Ordering::Relaxed);
    }

    #[test]
    fn with_a_part_per_thread_part_i_runs_on_thread_i() {
        let team = Team::new(3, DEFAULT_SPIN);
        let caller = std::thread::current().id();
        for parts in [2, 3] {
            for _ in 0..200 {
                let names: Vec<Mutex<Option<(std::thread::ThreadId, String)>>> = (0..parts).map(|_| Mutex::new(None)).collect();
                let started = AtomicUsize::new(0);
                team.run(parts, &|i| {
                    let t = std::thread::current();
                    *names[i].lock().unwrap() = Some((t.id(), t.name().unwrap_or("").to_string()));
                    started.fetch_add(1, Ordering::SeqCst);
                    // The caller's part outlasts the workers' start (else it takes their parts).
                    if i == 0 {
                        wait_for("every part starts", || started.load(Ordering::SeqCst) == parts);
                    }
                });
                let names: Vec<_> = names.into_iter().map(|n| n.into_inner().unwrap().unwrap()).collect();
                assert_eq!(names[0].0, caller, "part 0 of {parts} ran off the calling thread");
                for (i, (_, name)) in names.iter().enumerate().skip(1) {
                    assert_eq!(name, &format!("duet-cpu-{}", i - 1), "part {i} of {parts}");
                }
            }
        }
    }

    /// Workers that sleep at once (spin 0) wake too late for parts that take no time: the
    /// caller, its part done, takes theirs. Every part still runs once, and some on the caller.
    #[test]
    fn the_caller_takes_the_parts_no_worker_has_taken() {
        let team = Team::new(3, Duration::ZERO);
        let caller = std::thread::current().id();
        let on_caller = AtomicUsize::new(0);
        for parts in [2, 3] {
            for _ in 0..300 {
                let hits: Vec<AtomicUsize> = (0..parts).map(|_| AtomicUsize::new(0)).collect();
                team.run(parts, &|i| {
                    hits[i].fetch_add(1, Ordering::Relaxed);
                    if i > 0 && std::thread::current().id() == caller {
                        on_caller.fetch_add(1, Ordering::Relaxed);
                    }
                });
                assert!(hits.iter().all(|h| h.load(Ordering::Relaxed) == 1), "{parts} parts: {hits:?}");
            }
        }
        assert!(on_caller.load(Ordering::Relaxed) > 0, "the caller never took a sleeping worker's part");
    }

    #[test]
    fn a_panicking_part_panics_the_caller_after_all_parts_end() {
        // Claimed parts (8 on 3 threads) and parts pinned to the workers (3 on 3).
        let team = Team::new(3, DEFAULT_SPIN);
        for (parts, failing) in [(8, 3), (3, 1), (3, 2)] {
            let ran = AtomicUsize::new(0);
            let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                team.run(parts, &|i| {
                    ran.fetch_add(1, Ordering::Relaxed);
                    assert!(i != failing, "part {failing} fails");
                })
            }));
            assert!(r.is_err(), "{parts} parts");
            assert_eq!(ran.load(Ordering::Relaxed), parts);
            // The team still works afterwards.
            let n = AtomicUsize::new(0);
            team.run(4, &|_| {
                n.fetch_add(1, Ordering::Relaxed);
            });
            assert_eq!(n.load(Ordering::Relaxed), 4);
        }
    }
}
