//! `scripts/table1.sh --quick --pretrained`: the whole reproduction (labels, three variants, the
//! solo pretraining and the twin started from it, the evaluators with a committee of three
//! consistency seeds, eval) on a tiny set, and its resumption (a second run trains nothing again).

use std::process::Command;

#[test]
fn table1_quick_with_pretraining_makes_the_table_and_resumes_without_training_again() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = std::env::temp_dir().join(format!("duet-table1-quick-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&out);
    let run = || {
        let o = Command::new("bash").arg(root.join("scripts/table1.sh")).arg("--quick").arg("--pretrained").arg("--out").arg(&out).env("DUET_CLI", env!("CARGO_BIN_EXE_engine-cli")).output().unwrap();
        let log = format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert!(o.status.success(), "table1.sh --quick failed:\n{log}");
        log
    };
    let first = run();
    assert!(first.contains("initialised ") && first.contains("blocks.*.motion_cross_attn."), "the pretrained twin starts from the solo model, its motion cross-attention new:\n{first}");
    let table = std::fs::read_to_string(out.join("table1.md")).unwrap();
    for (row, of) in [("| ground truth |", ""), ("| single (", ""), ("| twin-no-cross (", ""), ("| twin (", "/twin)"), ("| twin (", "/twin+pretrained)")] {
        let line = table.lines().find(|l| l.starts_with(row) && l.contains(of)).unwrap_or_else(|| panic!("no row {row}..{of} in\n{table}"));
        // Five figures, each "mean ± half-width".
        assert_eq!(line.matches('±').count(), 5, "{line}");
    }
    let times = std::fs::read_to_string(out.join("times.txt")).unwrap();
    assert!(times.contains("weight average 0.999"), "the variants are sampled from their weight average by default:\n{times}");
    for part in ["data:", "label:", "train single:", "train twin:", "data solo:", "train solo:", "train twin+pretrained:", "evaluator consistency:", "evaluator consistency seed 3:", "eval:"] {
        assert!(times.contains(part), "times.txt lacks '{part}':\n{times}");
    }
    let again = run();
    assert_eq!(again.matches("nothing to do").count(), 10, "every variant, the solo model and every evaluator should be finished already:\n{again}");
    // Their lines in times.txt say they were resumed (their few seconds are not a training's time).
    let times = std::fs::read_to_string(out.join("times.txt")).unwrap();
    assert_eq!(times.lines().filter(|l| l.ends_with(" s (resumed)")).count(), 10, "the second run's parts are not marked as resumed:\n{times}");
    let _ = std::fs::remove_dir_all(&out);
}
