//! `--cache-bytes` means what it says: the weight the shape cache charges for an entry
//! ([`pdcmatch::methods::shape_bytes_with_memos`]) is checked against the heap bytes a
//! prepared shape really keeps, measured with a counting global allocator, for the server's
//! preparation (gradients on, k = 200) and after a match fills the method's memo.

mod support;

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicIsize, Ordering};

use pdcmatch::CancelFlag;
use pdcmatch::mesh::ReadInfo;
use pdcmatch::prepare::{PrepareParams, prepare_mesh};

/// Heap bytes allocated and not yet freed, by every thread.
static LIVE: AtomicIsize = AtomicIsize::new(0);

struct Counting;

// SAFETY: every call forwards to `System` with the caller's layout; only a counter is added.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
        LIVE.fetch_add(layout.size() as isize, Ordering::Relaxed);
        unsafe { System.alloc(layout) }
    }

    unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
        LIVE.fetch_sub(layout.size() as isize, Ordering::Relaxed);
        unsafe { System.dealloc(ptr, layout) }
    }

    unsafe fn alloc_zeroed(&self, layout: Layout) -> *mut u8 {
        LIVE.fetch_add(layout.size() as isize, Ordering::Relaxed);
        unsafe { System.alloc_zeroed(layout) }
    }

    unsafe fn realloc(&self, ptr: *mut u8, layout: Layout, new_size: usize) -> *mut u8 {
        LIVE.fetch_add(
            new_size as isize - layout.size() as isize,
            Ordering::Relaxed,
        );
        unsafe { System.realloc(ptr, layout, new_size) }
    }
}

#[global_allocator]
static ALLOC: Counting = Counting;

fn live() -> i64 {
    LIVE.load(Ordering::SeqCst) as i64
}

#[test]
fn the_cache_weight_of_a_shape_is_its_real_size() {
    let matcher = pdcmatch::server::matcher_by_name("axiomatic").unwrap();
    let mut params = PrepareParams::for_method(matcher.as_ref(), 200, 1).unwrap();
    params.gradients = true;
    let cancel = CancelFlag::new();
    let info = ReadInfo::default();
    // Warm-up on a shape of the same size: one-time allocations (thread pools, lazies,
    // scratch buffers sized by the shape) do not count against the measured shape.
    let warm = prepare_mesh(support::shape(100, 50, 0.1), &info, &params, &cancel).unwrap();
    let _ = matcher.match_shapes(&warm, &warm, &cancel).unwrap();
    drop(warm);

    let mesh = support::shape(100, 50, 0.3);
    let before = live();
    let shape = prepare_mesh(mesh, &info, &params, &cancel).unwrap();
    let kept = live() - before;
    let base = pdcmatch::store::shape_bytes(&shape) as i64;
    let weight = pdcmatch::methods::shape_bytes_with_memos(&shape) as i64;

    // The memo the method fills on first use, with the match result dropped.
    let before = live();
    let result = matcher.match_shapes(&shape, &shape, &cancel).unwrap();
    drop(result);
    let memo = live() - before;
    eprintln!(
        "5000-vertex shape, k = 200: kept {kept} B, shape_bytes {base} B; memo kept {memo} B, \
         counted {} B; weight {weight} B vs real {} B",
        weight - base,
        kept + memo
    );
    let real = (kept + memo) as f64;
    let ratio = weight as f64 / real;
    assert!(
        (0.9..=1.25).contains(&ratio),
        "the cache weighs a shape at {weight} B but it keeps {} B (ratio {ratio:.3})",
        kept + memo
    );
}
