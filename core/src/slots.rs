//! Slot masks for display: per-patch winners, upsampled to the camera image.

/// SPOT's own palette: slot `k` is drawn in colour `k` (recordings and the desktop app).
pub const SLOT_COLORS: [[u8; 3]; 7] = [
    [0xe6, 0x19, 0x4b],
    [0x3c, 0xb4, 0x4b],
    [0xff, 0xe1, 0x19],
    [0x43, 0x63, 0xd8],
    [0xf5, 0x82, 0x31],
    [0x91, 0x1e, 0xb4],
    [0x46, 0xf0, 0xf0],
];

/// Slot `k` is drawn with class id `k + 1`; 0 stays the transparent background.
pub fn slot_class_id(slot: usize) -> u16 {
    slot as u16 + 1
}

/// The winning slot's class id for every pixel of a `width × height` image, from the
/// row-major `grid × grid` per-patch winners: pixel (x, y) lies in patch
/// (⌊y·grid/height⌋, ⌊x·grid/width⌋), so a 224² image gets exact 16-pixel blocks.
pub fn upsample_patch_winners(winners: &[u32], grid: usize, width: u32, height: u32) -> Vec<u8> {
    assert_eq!(winners.len(), grid * grid, "one winner per patch");
    let (w, h) = (width as usize, height as usize);
    let mut out = Vec::with_capacity(w * h);
    for y in 0..h {
        let row = y * grid / h;
        for x in 0..w {
            let col = x * grid / w;
            out.push(slot_class_id(winners[row * grid + col] as usize) as u8);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn patches_become_exact_16_pixel_blocks_at_224() {
        let winners: Vec<u32> = (0..196).map(|p| (p % 7) as u32).collect();
        let img = upsample_patch_winners(&winners, 14, 224, 224);
        assert_eq!(img.len(), 224 * 224);
        for y in 0..224 {
            for x in 0..224 {
                let p = (y / 16) * 14 + x / 16;
                assert_eq!(img[y * 224 + x] as u32, winners[p] + 1);
            }
        }
    }

    #[test]
    fn any_image_size_is_covered_by_the_grid() {
        let winners: Vec<u32> = (0..196).map(|p| (p / 14 % 7) as u32).collect(); // by row
        let img = upsample_patch_winners(&winners, 14, 128, 128);
        assert_eq!(img.len(), 128 * 128);
        assert_eq!(img[0], 1); // row 0 → slot 0
        assert_eq!(img[127 * 128], winners[13 * 14] as u8 + 1); // last pixel row → last patch row
    }
}
