//! An ignored timing harness (`cargo test --release -- --ignored timing`).

use super::*;
use std::time::Instant;

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.partial_cmp(b).unwrap());
    v[v.len() / 2]
}

fn time(label: &str, reps: usize, mut f: impl FnMut()) {
    f();
    let runs: Vec<f64> = (0..reps)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64() * 1e3
        })
        .collect();
    let min = runs.iter().cloned().fold(f64::INFINITY, f64::min);
    eprintln!("{label:<44} {:>7.2} ms median, {min:>7.2} min (of {reps})", median(runs));
}

/// Stage times per batch of 9 frames:
/// `FNAV_PIXELS_FRAMES=dir cargo test --release -p fnav-core --lib pixels::timing -- --ignored --nocapture`
/// (`dir` holds the JPEGs, e.g. those bench/bench_pixels.py encodes; a synthetic PNG otherwise).
#[test]
#[ignore]
fn stage_times() {
    let frames: Vec<Vec<u8>> = match std::env::var("FNAV_PIXELS_FRAMES") {
        Ok(dir) => {
            let mut paths: Vec<_> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap().path()).collect();
            paths.sort();
            paths.iter().map(|p| std::fs::read(p).unwrap()).collect()
        }
        Err(_) => {
            let (w, h) = (640, 480);
            let data: Vec<u8> = (0..w * h * 3).map(|i| ((i * 7 + i / (w * 3) * 13) % 256) as u8).collect();
            let mut out = Vec::new();
            {
                let mut enc = png::Encoder::new(&mut out, w as u32, h as u32);
                enc.set_color(png::ColorType::Rgb);
                let mut wr = enc.write_header().unwrap();
                wr.write_image_data(&data).unwrap();
            }
            vec![out; 9]
        }
    };
    let refs: Vec<&[u8]> = frames.iter().map(|f| f.as_slice()).collect();
    let reps = 15;
    if std::env::var("FNAV_PIXELS_PROFILE_FILL").is_ok() {
        // Only the whole path on warm buffers, for a profiler.
        let opts = BatchOptions { qwen: Some(QwenOptions::default()), vggt: Some(VggtOptions::default()), threads: 1 };
        let plan = BatchPlan::new(&refs, &opts).unwrap();
        let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
        time("fill, both outputs, warm buffers", 100, || plan.fill(&refs, &mut qo, &mut vo).unwrap());
        return;
    }
    let n = refs.len();
    let mut rgb = Vec::new();
    time(&format!("decode x{n}"), reps, || {
        for b in &refs {
            decode_rgb_into(b, &mut rgb).unwrap();
        }
    });
    let (w, h) = decode_rgb_into(refs[0], &mut rgb).unwrap();
    let mut planes = vec![0u8; 3 * w * h];
    time(&format!("deinterleave x{n}"), reps, || {
        for _ in 0..n {
            kernels::deinterleave(&rgb, &mut planes);
        }
    });
    let (vh, vw, _, _) = vggt_geometry(h, w, &VggtOptions::default());
    let (mut out, mut tmp) = (Vec::new(), Vec::new());
    time(&format!("resize {w}x{h} -> {vw}x{vh} x{n}"), reps, || {
        for _ in 0..n {
            kernels::resize_planes(&planes, h, w, vh, vw, 0..vh, &mut out, &mut tmp);
        }
    });
    let img = Rgb8 { width: w, height: h, data: rgb.clone() };
    time(&format!("resize (per-pixel reference) x{n}"), 3, || {
        for _ in 0..n {
            std::hint::black_box(resize_rgb8(&img, vw, vh));
        }
    });
    let mut unit = vec![0f32; 3 * vh * vw];
    time(&format!("to_unit x{n}"), reps, || {
        for _ in 0..n {
            kernels::to_unit(&out, &mut unit);
        }
    });
    let q = QwenOptions::default();
    let lut = [[0.5f32; 256]; 3];
    let mut pv = vec![0f32; (h / 16) * (w / 16) * 1536];
    time(&format!("patchify_u8 x{n} (warm buffer)"), reps, || {
        for _ in 0..n {
            kernels::patchify_u8(&mut pv, &planes, h, w, 16, 2, 2, &lut);
        }
    });
    let opts = BatchOptions { qwen: Some(q), vggt: Some(VggtOptions::default()), threads: 1 };
    let plan = BatchPlan::new(&refs, &opts).unwrap();
    let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
    time("fill, both outputs, warm buffers", reps, || plan.fill(&refs, &mut qo, &mut vo).unwrap());
    time("fill, both outputs, fresh buffers", reps, || {
        let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
        plan.fill(&refs, &mut qo, &mut vo).unwrap();
    });
    time("fresh buffers: allocate + first touch", reps, || {
        let (mut qo, mut vo) = (vec![0f32; plan.qwen_len()], vec![0f32; plan.vggt_len()]);
        qo.iter_mut().step_by(1024).for_each(|v| *v = 1.0);
        vo.iter_mut().step_by(1024).for_each(|v| *v = 1.0);
        std::hint::black_box((&qo, &vo));
    });
}
