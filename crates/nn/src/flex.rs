//! What manirep's CPU kernels (`conv`, `norm`, `act`, `optim_kernels`) need to know about burn's
//! `flex` backend: whether a tensor lives there, and its f32 values as a slice.

use burn::backend::flex::FlexTensor;
use burn::tensor::{DType, Device, TensorData};
use std::borrow::Cow;
use std::mem::MaybeUninit;
use std::sync::atomic::{AtomicBool, Ordering};

/// True for f32 tensors on the flex CPU device, with or without autodiff.
pub(crate) fn on_flex(device: &Device, dtype: DType) -> bool {
    dtype == DType::F32
        && matches!(
            device.clone().without_autodiff().as_dispatch(),
            burn::backend::DispatchDevice::Flex(_)
        )
}

/// The tensor's values in row-major order, borrowed when it is contiguous.
pub(crate) fn values(t: &FlexTensor) -> Cow<'_, [f32]> {
    match t.as_slice::<f32>() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(t.to_contiguous().as_slice::<f32>().unwrap().to_vec()),
    }
}

/// A uniquely owned, contiguous buffer of `t` (safe to update in place), copied only when `t`
/// is shared, strided or a view into a larger buffer.
pub(crate) fn owned(t: FlexTensor) -> FlexTensor {
    let whole = t.as_slice::<f32>().map(|s| s.len()) == Some(t.storage::<f32>().len());
    if t.is_unique() && whole {
        t
    } else {
        tensor(values(&t).into_owned(), t.layout().shape().to_vec())
    }
}

/// A flex tensor over `v` (no copy).
pub(crate) fn tensor(v: Vec<f32>, shape: Vec<usize>) -> FlexTensor {
    FlexTensor::from_data(TensorData::new(v, shape))
}

/// A vector of `len` values that `fill` writes in full, not zeroed first: zeroing is one more
/// single-threaded pass over memory that the kernels overwrite anyway.
///
/// # Safety
/// `fill` must write every element of the slice it is given.
pub(crate) unsafe fn filled(len: usize, fill: impl FnOnce(&mut [MaybeUninit<f32>])) -> Vec<f32> {
    let mut v = Vec::with_capacity(len);
    fill(&mut v.spare_capacity_mut()[..len]);
    // SAFETY: the caller's promise: all `len` values are written.
    unsafe { v.set_len(len) };
    v
}

/// A process-wide on/off setting that kernels read on every call (which kernels to use, which
/// arithmetic); off until set.
pub(crate) struct Switch(AtomicBool);

impl Switch {
    pub(crate) const fn off() -> Self {
        Self(AtomicBool::new(false))
    }
    pub(crate) fn set(&self, on: bool) {
        self.0.store(on, Ordering::Relaxed);
    }
    pub(crate) fn is_on(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}
