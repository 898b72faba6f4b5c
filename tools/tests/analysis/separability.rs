//! The separability analysis on indexes whose geometry is known: well separated scenarios give no confusion, a
//! scenario placed inside another's cluster is reported, and the heatmap PNG is written.

use failrag_index::*;
use failrag_tools::analysis::{draw_heatmap, separability};

fn index_with(points: &[(&str, [f32; 3])]) -> (tempfile::TempDir, Index) {
    let dir = tempfile::tempdir().expect("tempdir");
    let p = dir.path().join("s.fidx");
    let model = ModelIdentity { name: "m".into(), sha256: "00".into(), input_size: 224, embedding_dim: 3 };
    let comp = CompositionSettings {
        frames_per_window: 1,
        columns: 1,
        rows: 1,
        tile_width: 8,
        tile_height: 8,
        canvas_side: 8,
        background: [0; 3],
    };
    let ops = vec![OperationSettings { name: "op".into(), template_json: "{}".into(), composition: comp }];
    let mut w = IndexWriter::create(&p, model, ops, ElementType::F32).expect("create");
    for (i, (scenario, v)) in points.iter().enumerate() {
        let rec = EntryRecord {
            operation: "op".into(),
            scenario: scenario.to_string(),
            rate_hz: 1.0,
            instance: format!("i{i}"),
            ground_truth_json: "{}".into(),
        };
        w.push(rec, v, None).expect("push");
    }
    w.finish().expect("finish");
    let idx = Index::open(&p).expect("open");
    (dir, idx)
}

#[test]
fn separated_scenarios_have_no_confusion() {
    let (_d, idx) =
        index_with(&[("a", [1.0, 0.0, 0.0]), ("a", [0.99, 0.1, 0.0]), ("b", [0.0, 1.0, 0.0]), ("b", [0.1, 0.99, 0.0])]);
    let s = &separability(&idx)[0];
    assert!(s.confusions.is_empty(), "{:?}", s.confusions);
    assert_eq!(s.scenarios, vec!["a", "b"]);
    // Mean over the 12 ordered pairs i != j: 4 near-zero within-scenario pairs and 8 near-one across.
    assert!(s.mean_distance > 0.55 && s.mean_distance < 0.7, "{}", s.mean_distance);
    let png = _d.path().join("op.png");
    draw_heatmap(s, &png).expect("draws");
    let img = image::open(&png).expect("a PNG");
    assert!(img.width() > 200 && img.height() > 100);
}

#[test]
fn a_scenario_inside_another_cluster_is_reported() {
    let (_d, idx) = index_with(&[("a", [1.0, 0.0, 0.0]), ("a", [0.0, 0.0, 1.0]), ("b", [0.98, 0.2, 0.0])]);
    let s = &separability(&idx)[0];
    // b's only entry is nearest to a's first; a's first is nearest to b: both directions are confusions.
    assert!(s.confusions.contains(&("b".to_string(), "a".to_string(), 1)), "{:?}", s.confusions);
    assert!(s.confusions.contains(&("a".to_string(), "b".to_string(), 1)), "{:?}", s.confusions);
}
