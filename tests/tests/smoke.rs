use duet_tests::*;
#[test]
fn smoke() {
    let g = gpu();
    let c = cpu();
    let a = random(33 * 7, 1, 1.0);
    let b = random(7 * 65, 2, 1.0);
    let cg = g.matmul(&g.tensor(&[33, 7], &a), &g.tensor(&[7, 65], &b), Default::default());
    let cc = c.matmul(&c.tensor(&[33, 7], &a), &c.tensor(&[7, 65], &b), Default::default());
    assert_close("mm", &cg.to_vec(), &cc.to_vec(), 1e-6, 1e-4);
}
