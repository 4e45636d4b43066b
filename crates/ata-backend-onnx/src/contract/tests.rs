use super::*;

fn meta() -> BTreeMap<String, String> {
    [
        ("ata.contract", "1"),
        ("ata.cameras", "front,wrist"),
        ("ata.image_width", "16"),
        ("ata.image_height", "16"),
        ("ata.grid_rows", "2"),
        ("ata.grid_cols", "2"),
        ("ata.camera.wrist.image_width", "8"),
        ("ata.camera.wrist.image_height", "8"),
        ("ata.camera.front.token_offset", "1"),
        ("ata.camera.wrist.token_offset", "5"),
        ("ata.instruction", "bytes"),
        ("ata.state_layout", "eef_pos,gripper:1"),
        ("ata.action_horizon", "2"),
        ("ata.action_dim", "3"),
        ("ata.num_layers", "4"),
        ("ata.attention_layers", "1,3"),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v.to_string()))
    .collect()
}

fn t(name: &str, dtype: ElementType, shape: &[i64]) -> TensorInfo {
    TensorInfo { name: name.into(), dtype, shape: Some(shape.to_vec()) }
}

fn inputs() -> Vec<TensorInfo> {
    vec![
        t("image_front", ElementType::Float32, &[-1, 3, 16, 16]),
        t("image_wrist", ElementType::Float32, &[1, 3, 8, 8]),
        t("instruction", ElementType::Int64, &[1, 12]),
        t("state", ElementType::Float32, &[1, 4]),
    ]
}

fn outputs() -> Vec<TensorInfo> {
    vec![
        t("actions", ElementType::Float32, &[1, 2, 3]),
        t("attention", ElementType::Float32, &[1, 2, 4, 20]),
    ]
}

fn err(m: &BTreeMap<String, String>, i: &[TensorInfo], o: &[TensorInfo]) -> ContractError {
    Contract::from_signature(m, i, o).unwrap_err()
}

#[test]
fn a_good_model_is_read() {
    let c = Contract::from_signature(&meta(), &inputs(), &outputs()).unwrap();
    assert_eq!(c.cameras.len(), 2);
    assert_eq!((c.cameras[1].width, c.cameras[1].grid_rows, c.cameras[1].token_offset), (8, 2, 5));
    assert_eq!(c.instruction, Some(InstructionEncoding::Bytes { tokens: 12, int32: false }));
    assert_eq!(c.state.as_ref().map(|s| s.1), Some(Some(4)));
    let a = c.attention.unwrap();
    assert_eq!((a.layers, a.heads, a.seq_len), (vec![1, 3], Some(4), Some(20)));
    assert_eq!(c.image_mean, [0.0; 3]);
    assert!(c.warnings.is_empty(), "{:?}", c.warnings);
}

#[test]
fn optional_parts_may_be_absent() {
    let mut m = meta();
    m.remove("ata.instruction");
    m.remove("ata.state_layout");
    m.remove("ata.attention_layers");
    m.insert("ata.camera.front.grid_rowz".into(), "2".into());
    let i = &inputs()[..2];
    let c = Contract::from_signature(&m, i, &outputs()[..1]).unwrap();
    assert!(c.instruction.is_none() && c.state.is_none() && c.attention.is_none());
    assert_eq!(c.warnings.len(), 1);
    assert!(c.warnings[0].contains("ata.camera.front.grid_rowz"), "{:?}", c.warnings);
}

#[test]
fn wrong_input_names_are_named() {
    let mut i = inputs();
    i[0].name = "img_front".into();
    let e = err(&meta(), &i, &outputs());
    assert_eq!(e.field, "input img_front");
    assert!(e.reason.contains("image_front, image_wrist, instruction, state"), "{e}");
    let e = err(&meta(), &inputs()[1..], &outputs());
    assert_eq!(e.field, "input image_front");
    assert!(e.reason.starts_with("missing: camera \"front\""), "{e}");
}

#[test]
fn wrong_shapes_and_types_are_named() {
    let mut i = inputs();
    i[1].shape = Some(vec![1, 3, 8, 9]);
    let e = err(&meta(), &i, &outputs());
    assert_eq!(e.field, "input image_wrist");
    assert!(e.reason.contains("float32 [1, 3, 8, 8]") && e.reason.contains("[1, 3, 8, 9]"), "{e}");
    let mut i = inputs();
    i[0].dtype = ElementType::Other("uint8".into());
    assert!(err(&meta(), &i, &outputs()).reason.contains("got uint8 [?, 3, 16, 16]"));
    let mut i = inputs();
    i[0].shape = Some(vec![2, 3, 16, 16]);
    assert!(err(&meta(), &i, &outputs()).reason.contains("batch dimension"));
    let mut i = inputs();
    i[3].shape = Some(vec![1, 5]);
    let e = err(&meta(), &i, &outputs());
    assert_eq!(e.field, "input state");
    assert!(e.reason.contains("has 5 values") && e.reason.contains("makes 4"), "{e}");
    let mut i = inputs();
    i[2].shape = Some(vec![1, -1]);
    assert_eq!(err(&meta(), &i, &outputs()).field, "metadata ata.instruction_tokens");
    let mut m = meta();
    m.insert("ata.instruction_tokens".into(), "13".into());
    assert!(err(&m, &inputs(), &outputs()).reason.contains("has 12 tokens"));
}

#[test]
fn nhwc_layout_is_checked() {
    let mut m = meta();
    m.insert("ata.image_layout".into(), "nhwc".into());
    let e = err(&m, &inputs(), &outputs());
    assert!(e.reason.contains("float32 [1, 16, 16, 3]"), "{e}");
    let mut i = inputs();
    i[0].shape = Some(vec![1, 16, 16, 3]);
    i[1].shape = Some(vec![1, 8, 8, 3]);
    assert_eq!(
        Contract::from_signature(&m, &i, &outputs()).unwrap().image_layout,
        ImageLayout::Nhwc
    );
    m.insert("ata.image_layout".into(), "chw".into());
    assert_eq!(err(&m, &i, &outputs()).field, "metadata ata.image_layout");
}

#[test]
fn outputs_are_checked() {
    let e = err(&meta(), &inputs(), &outputs()[1..]);
    assert_eq!(e.field, "output actions");
    assert!(e.reason.contains("outputs are: attention"), "{e}");
    let mut o = outputs();
    o[0].shape = Some(vec![1, 3, 3]);
    assert!(err(&meta(), &inputs(), &o).reason.contains("ata.action_horizon = 2"));
    let mut o = outputs();
    o[0].shape = Some(vec![2, 3]);
    assert!(Contract::from_signature(&meta(), &inputs(), &o).is_ok());
    let mut o = outputs();
    o[1].shape = Some(vec![1, 4, 4, 20]);
    let e = err(&meta(), &inputs(), &o);
    assert_eq!(e.field, "output attention");
    assert!(e.reason.contains("2 exported layers"), "{e}");
    let mut o = outputs();
    o[1].shape = Some(vec![1, 2, 4, 8]);
    let e = err(&meta(), &inputs(), &o);
    assert_eq!(e.field, "metadata ata.camera.wrist.token_offset");
    assert!(e.reason.contains("5..9 run past") && e.reason.contains("sequence of 8"), "{e}");
}

#[test]
fn metadata_errors_name_the_key() {
    let cases: &[(&str, Option<&str>, &str)] = &[
        ("ata.contract", None, "does not declare the ata ONNX contract"),
        ("ata.contract", Some("2"), "not supported"),
        ("ata.action_dim", None, "missing"),
        ("ata.action_dim", Some("0"), "integer >= 1"),
        ("ata.num_layers", Some("x"), "integer >= 1"),
        ("ata.cameras", Some("front,front"), "listed twice"),
        ("ata.cameras", Some("front,"), "camera name"),
        ("ata.camera.wrist.token_offset", Some("3"), "overlap"),
        ("ata.attention_layers", Some("1,4"), "below ata.num_layers = 4"),
        ("ata.attention_layers", Some("1,1"), "listed twice"),
        ("ata.state_layout", Some("eef_pos,wat"), "unknown item"),
        ("ata.instruction", Some("sentencepiece"), "\"bytes\" or \"embedding"),
        ("ata.image_std", Some("1,0,1"), "> 0"),
        ("ata.image_mean", Some("1,2"), "3 comma-separated"),
    ];
    for (key, value, want) in cases {
        let mut m = meta();
        match value {
            Some(v) => m.insert(key.to_string(), v.to_string()),
            None => m.remove(*key),
        };
        let e = err(&m, &inputs(), &outputs());
        assert!(e.field.ends_with(key), "{key}: {e}");
        assert!(e.reason.contains(want), "{key}: {e}");
    }
    let mut m = meta();
    m.remove("ata.grid_rows");
    let e = err(&m, &inputs(), &outputs());
    assert_eq!(e.field, "metadata ata.camera.front.grid_rows");
    assert!(e.reason.contains("nor is ata.grid_rows set"), "{e}");
}

#[test]
fn instruction_and_state_need_their_metadata() {
    let mut m = meta();
    m.remove("ata.instruction");
    assert_eq!(err(&m, &inputs(), &outputs()).field, "metadata ata.instruction");
    let mut m = meta();
    m.remove("ata.state_layout");
    assert_eq!(err(&m, &inputs(), &outputs()).field, "metadata ata.state_layout");
    let i: Vec<TensorInfo> = inputs().into_iter().filter(|t| t.name != "state").collect();
    assert!(err(&meta(), &i, &outputs()).reason.contains("no input \"state\""));
    let mut m = meta();
    m.insert("ata.instruction".into(), "embedding:text".into());
    let mut i = inputs();
    i[2] = t("instruction", ElementType::Float32, &[1, 384]);
    let c = Contract::from_signature(&m, &i, &outputs()).unwrap();
    assert_eq!(
        c.instruction,
        Some(InstructionEncoding::Embedding { key: "text".into(), dim: Some(384) })
    );
}
