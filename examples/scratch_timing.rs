use std::path::Path;
use std::time::Instant;
use recell::model::Model;
fn main() {
    let model = Model::load(Path::new("models/default"), &[1, 8, 128]).unwrap();
    let b = &model.bundle;
    let mut inf = model.inference().unwrap();
    for batch in [1usize, 8, 128] {
        let frames = vec![0.1f32; batch * b.input.width];
        let window = (b.past + 1) * b.encoding_size;
        let past = vec![0.1f32; batch * window];
        let prev = vec![0.1f32; batch * b.latent_size];
        let mut out = Vec::new();
        let n = 2000 / batch.max(1) + 20;
        let t = Instant::now(); for _ in 0..n { out.clear(); inf.encode(&frames, batch, &mut out).unwrap(); } let enc = t.elapsed() / n as u32;
        let t = Instant::now(); for _ in 0..n { out.clear(); inf.step(&past, &past, &prev, batch, &mut out).unwrap(); } let step = t.elapsed() / n as u32;
        let lat = out.clone();
        let t = Instant::now(); for _ in 0..n { out.clear(); inf.decode(&lat, batch, &mut out).unwrap(); } let dec = t.elapsed() / n as u32;
        println!("batch {batch}: encode {enc:?} step {step:?} decode {dec:?}");
    }
}
