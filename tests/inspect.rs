//! End-to-end: `maxv1 inspect` on the tiny reference checkpoint gives transformers' logits.

use std::path::Path;

use maxv1_e2e::maxv1;
use safetensors::SafeTensors;

#[test]
fn inspect_dumps_the_reference_logits() {
    let tiny = Path::new(env!("CARGO_MANIFEST_DIR")).join("maxv1-model/tests/fixtures/tiny");
    let d = tempfile::tempdir().unwrap();
    let dump = d.path().join("dump.safetensors");
    let model = tiny.join("tied");
    maxv1(&[
        "inspect",
        "--model",
        model.to_str().unwrap(),
        "--image",
        tiny.join("image.png").to_str().unwrap(),
        "--prompt",
        "You want follow the road. Every 0.5s",
        "--generate",
        "4",
        "--dump",
        dump.to_str().unwrap(),
    ])
    .unwrap();
    let ours = std::fs::read(&dump).unwrap();
    let ours = SafeTensors::deserialize(&ours).unwrap();
    let reference = std::fs::read(model.join("reference.safetensors")).unwrap();
    let reference = SafeTensors::deserialize(&reference).unwrap();
    assert_eq!(ours.tensor("input_ids").unwrap().data(), reference.tensor("input_ids").unwrap().data());
    let a: Vec<f32> = bytemuck::pod_collect_to_vec(ours.tensor("logits").unwrap().data());
    let b: Vec<f32> = bytemuck::pod_collect_to_vec(reference.tensor("logits").unwrap().data());
    let worst = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
    assert!(worst < 1e-4, "{worst}");
    assert_eq!(ours.tensor("last_hidden_state").unwrap().shape(), &[77, 128]);
    // A folder without a checkpoint is a clear error.
    let e =
        maxv1(&["inspect", "--model", d.path().to_str().unwrap(), "--image", "x.png", "--prompt", "p"]).unwrap_err();
    assert!(format!("{e:#}").contains("config.json"), "{e:#}");
}
