//! The operators' share of tract's rayon pool: how many threads the current inference may use, running one
//! operator's parts on them, and the output pointer their workers write disjoint parts through.

/// The threads of tract's pool the current inference may use (1 without one).
pub(crate) fn pool_threads() -> usize {
    match tract_linalg::multithread::current_tract_executor() {
        tract_linalg::multithread::Executor::MultiThread(pool) => pool.current_num_threads(),
        _ => 1,
    }
}

/// Runs `worker` on up to `threads` threads of tract's pool at once (this one included), or once on this thread
/// when there is no pool or `parts` is 1. The workers share the work through a counter of their own.
pub(crate) fn on_pool(threads: usize, parts: usize, worker: impl Fn() + Sync) {
    match tract_linalg::multithread::current_tract_executor() {
        tract_linalg::multithread::Executor::MultiThread(pool) if threads > 1 && parts > 1 => pool.install(|| {
            rayon::in_place_scope(|s| {
                for _ in 1..threads.min(parts) {
                    s.spawn(|_| worker());
                }
                worker();
            })
        }),
        _ => worker(),
    }
}

/// [`on_pool`] after a first phase: `prepare(i)` for each `i` in `0..prepared`, taken by the workers as they come,
/// then `worker()` on each of them once every `prepare` has returned (the second phase reads what the first wrote).
/// Why: the activations' copy (and for int8 their quantization) ran on the one thread that runs the pass while the
/// pool's other threads waited for the panels.
pub(crate) fn on_pool_prepared(
    threads: usize,
    parts: usize,
    prepared: usize,
    prepare: impl Fn(usize) + Sync,
    worker: impl Fn() + Sync,
) {
    use std::sync::atomic::{AtomicUsize, Ordering};
    /// Counts a part as done when its call ends, returning or unwinding: a worker never waits on a part whose
    /// thread panicked (the panic comes out of the pool's scope afterwards).
    struct Done<'a>(&'a AtomicUsize);
    impl Drop for Done<'_> {
        fn drop(&mut self) {
            self.0.fetch_add(1, Ordering::Release);
        }
    }
    let (next, done) = (AtomicUsize::new(0), AtomicUsize::new(0));
    on_pool(threads, parts, || {
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            if i >= prepared {
                break;
            }
            let _done = Done(&done);
            prepare(i);
        }
        // Only parts some worker has taken are left, and each is being run: the wait is a part's time at most.
        let mut spins = 0u32;
        while done.load(Ordering::Acquire) < prepared {
            if spins < 4096 {
                std::hint::spin_loop();
                spins += 1;
            } else {
                std::thread::yield_now();
            }
        }
        worker();
    });
}

/// An output buffer shared by the workers of one operator (dense.rs, dense_i8.rs, attention.rs), each of which
/// writes a part no other touches (a panel's columns, a head's elements) while nothing reads it.
#[derive(Clone, Copy)]
pub(crate) struct SendPtr<T = f32>(pub(crate) *mut T);
// SAFETY: the workers of an operator write disjoint parts of the buffer (see the type's comment and each user).
unsafe impl<T> Send for SendPtr<T> {}
// SAFETY: as for Send: no two threads write the same element through it, and nothing reads it meanwhile.
unsafe impl<T> Sync for SendPtr<T> {}
impl<T> SendPtr<T> {
    pub(crate) fn get(self) -> *mut T {
        self.0
    }
}
