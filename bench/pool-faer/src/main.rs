//! Mean-pools [n, patches, dim] f32 patch features to [n, dim] three ways and prints a table:
//! fnav-core's plain loop (what ships), faer's matrix product with a ones vector, and a memcpy
//! of the input as the memory-bandwidth floor. Medians of 15 runs.

use std::time::Instant;

use faer::Mat;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    median((0..runs).map(|_| {
        let t = Instant::now();
        f();
        t.elapsed().as_secs_f64()
    }).collect())
}

fn main() {
    let (n, dim) = (64usize, 2048usize);
    println!("| patches per frame | threads | plain loop (fnav-core) | faer (ones^T x patches) | copy of the input (read + write) | faer / loop |");
    println!("|---:|---:|---:|---:|---:|---:|");
    for patches in [391usize, 1610] {
        let data: Vec<f32> = (0..n * patches * dim).map(|i| ((i * 2654435761) % 1000) as f32 / 1000.0).collect();
        for threads in [1usize, 2] {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let loop_s = time(15, || {
                std::hint::black_box(fnav_core::features::cache::pool_patches(&pool, &data, n, patches, dim, false));
            });
            let par = if threads == 1 { faer::Par::Seq } else { faer::Par::rayon(threads) };
            let ones = Mat::<f32>::from_fn(1, patches, |_, _| 1.0 / patches as f32);
            let frames: Vec<Mat<f32>> = (0..n)
                .map(|k| Mat::from_fn(patches, dim, |r, c| data[(k * patches + r) * dim + c]))
                .collect();
            let mut out = Mat::<f32>::zeros(1, dim);
            let faer_s = time(15, || {
                for m in &frames {
                    faer::linalg::matmul::matmul(out.as_mut(), faer::Accum::Replace, ones.as_ref(), m.as_ref(), 1.0, par);
                    std::hint::black_box(&out);
                }
            });
            let mut copy = vec![0f32; data.len()];
            let copy_s = time(15, || {
                copy.copy_from_slice(&data);
                std::hint::black_box(&copy);
            });
            println!(
                "| {patches} | {threads} | {:.2} ms | {:.2} ms | {:.2} ms | {:.2}x |",
                loop_s * 1e3, faer_s * 1e3, copy_s * 1e3, faer_s / loop_s
            );
        }
    }
}
