//! The temporaries of a call (arguments in the primitive's layout, its scratchpad), reused
//! from call to call on each thread. A fresh buffer of the paper U-Net's 84 MB weight is
//! faulted in page by page at every pass; a reused one is not. Contents are never read before
//! oneDNN writes them, so reused buffers are not cleared.

use std::cell::RefCell;

/// Buffers kept per thread: a call needs at most one per argument plus the scratchpad.
const KEEP: usize = 6;

thread_local! {
    static FREE: RefCell<Vec<Vec<u8>>> = const { RefCell::new(Vec::new()) };
}

/// A buffer of at least `bytes` bytes: the smallest free one that is large enough, else the
/// largest grown, else a new one. Its length only ever grows: cutting it to `bytes` would
/// make the next, larger use of the same buffer clear the difference again.
pub fn take(bytes: usize) -> Vec<u8> {
    let mut buf = FREE.with(|f| {
        let mut free = f.borrow_mut();
        let fit = (0..free.len())
            .filter(|&i| free[i].capacity() >= bytes)
            .min_by_key(|&i| free[i].capacity());
        let pick = fit.or_else(|| (0..free.len()).max_by_key(|&i| free[i].capacity()));
        pick.map(|i| free.swap_remove(i)).unwrap_or_default()
    });
    if buf.len() < bytes {
        buf.resize(bytes, 0);
    }
    buf
}

/// Return buffers for later calls on this thread (the largest `KEEP` are kept).
pub fn give_back(bufs: Vec<Vec<u8>>) {
    FREE.with(|f| {
        let mut free = f.borrow_mut();
        free.extend(bufs.into_iter().filter(|b| b.capacity() > 0));
        free.sort_by_key(|b| std::cmp::Reverse(b.capacity()));
        free.truncate(KEEP);
    });
}
