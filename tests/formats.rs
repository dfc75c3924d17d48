//! The facts docs/FORMAT.md states, held against the code: the preprocessing test vector.

use std::path::PathBuf;

fn vectors() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("docs/vectors")
}

#[test]
fn the_preprocessing_test_vector_holds() {
    let png = image::open(vectors().join("mountaincar-frame.png"))
        .unwrap()
        .to_rgb8();
    assert_eq!((png.width(), png.height()), (600, 400));
    let want = std::fs::read(vectors().join("mountaincar-frame.u8")).unwrap();
    let got = cknet::env::Preprocess::mountaincar().apply(&png);
    assert_eq!(got.len(), 64 * 64);
    let differing = got.iter().zip(&want).filter(|(a, b)| a != b).count();
    assert_eq!(differing, 0, "{differing} of 4096 bytes differ");
    // The frame is the renderer's, so the vector also pins the MountainCar drawing.
    let rendered = cknet::env::EnvKind::MountainCar
        .simulator(&[-0.5, 0.0])
        .unwrap()
        .render();
    assert!(
        rendered.as_raw() == png.as_raw(),
        "the committed frame is a render of x = -0.5"
    );
}
