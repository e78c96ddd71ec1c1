//! Import time of a BraTS-sized label map (240 x 240 x 155, 1 mm, uint8), built in memory:
//! a tumour (labels 1, 2, 4 as BraTS numbers them: necrosis, oedema, enhancing) and a vessel
//! (label 5) to avoid. `cargo run --release --example imaging_bench [RUNS]`

use std::io::Write;
use std::time::Instant;

use ablation_planner::imaging::{self, ImportOptions};
use serde_json::json;

fn label_map() -> Vec<u8> {
    let (nx, ny, nz) = (240usize, 240usize, 155usize);
    let mut h = vec![0u8; 352];
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    for (i, d) in [3i16, nx as i16, ny as i16, nz as i16, 1, 1, 1, 1]
        .iter()
        .enumerate()
    {
        h[40 + 2 * i..42 + 2 * i].copy_from_slice(&d.to_le_bytes());
    }
    h[70..72].copy_from_slice(&2i16.to_le_bytes());
    h[72..74].copy_from_slice(&8i16.to_le_bytes());
    for (i, v) in [1.0f32, 1.0, 1.0, 1.0].iter().enumerate() {
        h[76 + 4 * i..80 + 4 * i].copy_from_slice(&v.to_le_bytes());
    }
    h[108..112].copy_from_slice(&352f32.to_le_bytes());
    h[123] = 2;
    h[254..256].copy_from_slice(&1i16.to_le_bytes());
    let srow = [
        [-1.0f32, 0.0, 0.0, 120.0],
        [0.0, -1.0, 0.0, 120.0],
        [0.0, 0.0, 1.0, -77.0],
    ];
    for (r, row) in srow.iter().enumerate() {
        for (c, v) in row.iter().enumerate() {
            h[280 + 16 * r + 4 * c..284 + 16 * r + 4 * c].copy_from_slice(&v.to_le_bytes());
        }
    }
    h[344..348].copy_from_slice(b"n+1\0");
    let mut data = vec![0u8; nx * ny * nz];
    let c = [130.0, 110.0, 90.0];
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let (x, y, z) = (i as f64 - c[0], j as f64 - c[1], k as f64 - c[2]);
                let r = ((x / 30.0).powi(2) + (y / 25.0).powi(2) + (z / 22.0).powi(2)).sqrt();
                let l = if r < 0.35 {
                    1
                } else if r < 0.7 {
                    4
                } else if r < 1.0 {
                    2
                } else if (y - 20.0).powi(2) + (z - 10.0).powi(2) < 9.0 {
                    5
                } else {
                    0
                };
                data[i + nx * (j + ny * k)] = l;
            }
        }
    }
    h.extend_from_slice(&data);
    h
}

fn main() {
    let runs: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let raw = label_map();
    let mut gz = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::default());
    gz.write_all(&raw).unwrap();
    let gz = gz.finish().unwrap();
    let o = ImportOptions::from_value(json!({"target": [1, 2, 4], "avoid": 5})).unwrap();
    for (name, bytes) in [(".nii.gz", &gz), (".nii", &raw)] {
        let mut times = Vec::new();
        let mut last = None;
        for _ in 0..runs {
            let t = Instant::now();
            last = Some(imaging::import(bytes, &o).unwrap());
            times.push(t.elapsed().as_secs_f64());
        }
        times.sort_by(f64::total_cmp);
        let r = last.unwrap().import;
        println!(
            "240 x 240 x 155 {name} ({} KB): median {:.3} s, min {:.3} s over {runs} runs; grid {} x {}, target {:.0} mm^3, {} unreachable columns",
            bytes.len() / 1024,
            times[runs / 2],
            times[0],
            r.grid.nx,
            r.grid.ny,
            r.target_volume,
            r.unreachable_columns
        );
    }
}
