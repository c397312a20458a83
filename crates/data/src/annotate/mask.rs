//! Active-object masks (Algorithm 1).

/// Algorithm 1: 1 where the instance id is one of `active`, else 0 (same length as `ids`).
pub fn active_mask(ids: &[u8], active: &[u8]) -> Vec<u8> {
    let mut table = [0u8; 256];
    for &a in active {
        table[a as usize] = 1;
    }
    ids.iter().map(|&i| table[i as usize]).collect()
}
