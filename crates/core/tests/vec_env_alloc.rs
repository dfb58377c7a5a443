//! A VecEnv step allocates nothing, on one thread or several. Its own test binary, because the
//! counting allocator sees every thread of the process and other tests would allocate.

#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering::SeqCst};

use herd_core::env::vec_env::{Actions, VecEnv};

static COUNTING: AtomicBool = AtomicBool::new(false);
static ALLOCATIONS: AtomicUsize = AtomicUsize::new(0);

struct CountingAllocator;

// SAFETY: forwards to the system allocator, only counting calls.
unsafe impl GlobalAlloc for CountingAllocator {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        if COUNTING.load(SeqCst) {
            ALLOCATIONS.fetch_add(1, SeqCst);
        }
        // SAFETY: the caller upholds `GlobalAlloc::alloc`'s contract.
        unsafe { System.alloc(layout) }
    }
    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        // SAFETY: `ptr` came from `System.alloc` with this layout.
        unsafe { System.dealloc(ptr, layout) }
    }
}

#[global_allocator]
static ALLOCATOR: CountingAllocator = CountingAllocator;

#[test]
fn vectorised_steps_do_not_allocate() {
    for (id, threads) in [("CartPole-v1", 1), ("CartPole-v1", 2), ("Pendulum-v1", 2), ("Acrobot-v1", 1)] {
        let n = 512;
        let mut v = VecEnv::make(id, n, 0, threads).unwrap();
        let discrete: Vec<i64> = (0..n as i64).map(|i| i % 2).collect();
        let continuous: Vec<f32> = (0..n).map(|i| (i % 5) as f32 - 2.0).collect();
        let cont = v.action_space().is_continuous();
        let step = |v: &mut VecEnv| {
            let a = if cont { Actions::Continuous(&continuous) } else { Actions::Discrete(&discrete) };
            v.step(a).unwrap();
        };
        // Warm up (first episode ends, buffers reach their capacity).
        for _ in 0..300 {
            step(&mut v);
        }
        ALLOCATIONS.store(0, SeqCst);
        COUNTING.store(true, SeqCst);
        let mut episodes = 0;
        for _ in 0..600 {
            step(&mut v);
            episodes += v.completed_episodes().len();
        }
        COUNTING.store(false, SeqCst);
        assert!(episodes > 0, "{id}: episodes ended and were recorded");
        assert_eq!(ALLOCATIONS.load(SeqCst), 0, "{id} with {threads} threads allocated while stepping");
    }
}
