//! Writes a small run folder (scalars, an image grid, a resume marker) to the folder given as
//! the first argument, for checking with TensorBoard itself: `scripts/check_tensorboard.py`.
use image::{Rgb, RgbImage};
use md4all_runtime::images::grid;
use md4all_runtime::RunDir;
use std::path::PathBuf;

fn main() -> anyhow::Result<()> {
    let root = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "tb-check".into()));
    let mut run = RunDir::create(&root, "example = true\n")?;
    for step in 0..5u64 {
        run.log(step * 10, &[("loss/total", 1.0 / (step as f64 + 1.0)), ("lr", 2e-4)])?;
    }
    let red = RgbImage::from_pixel(8, 6, Rgb([220, 30, 30]));
    let blue = RgbImage::from_pixel(8, 6, Rgb([30, 30, 220]));
    run.log_image(40, "samples", &grid(&[vec![red, blue]], 2))?;
    drop(run);
    let mut run = RunDir::resume(&root, 20)?;
    run.log(30, &[("loss/total", 0.3), ("lr", 2e-4)])?;
    println!("{}", root.display());
    Ok(())
}
