"""Random-weight models in the layouts of the two named real CLIP ViT-B/32 exports (docs/operator-manual.md,
"Getting a real CLIP ViT-B/32 ONNX export"), made from the conformance graphs of ../shared/conformance/clip (tiny,
random weights, real exporters), with onnxruntime's embedding of the conformance picture for each:

- Transformers.js (Hugging Face `Xenova/clip-vit-base-patch32`, `onnx/vision_model.onnx`): optimum's export of
  `CLIPVisionModelWithProjection`, input `pixel_values` [batch_size, num_channels, height, width] (all four
  symbolic, as optimum names them), outputs `image_embeds` and `last_hidden_state`.
- Transformers.js's `onnx/vision_model_quantized.onnx` beside it: onnxruntime's dynamic quantization of that file
  (uint8 weights, DynamicQuantizeLinear + MatMulInteger), which is how its conversion script makes the file.
- Immich (`immich-app/ViT-B-32__openai`, `visual/model.onnx`): open_clip's visual tower exported by Immich's
  exporter, `encode_image(image, normalize=True)` with `input_names=["image"]`, `output_names=["embedding"]` and no
  dynamic axes: batch fixed at 1, and the L2 normalisation in the graph (torch exports F.normalize as
  ReduceL2, Clip, Expand, Div).

Usage: python3 named_exports.py CONFORMANCE_DIR OUT_DIR   (needs onnx and onnxruntime)
"""
import json
import sys
from pathlib import Path

import numpy as np
import onnx
import onnxruntime
from onnx import helper, TensorProto
from onnxruntime.quantization import QuantType, quantize_dynamic


def set_dims(value_info, dims):
    shape = value_info.type.tensor_type.shape
    for d, want in zip(shape.dim, dims):
        if isinstance(want, str):
            d.ClearField("dim_value")
            d.dim_param = want
        else:
            d.ClearField("dim_param")
            d.dim_value = want


def rename(graph, old, new):
    for node in graph.node:
        node.input[:] = [new if i == old else i for i in node.input]
        node.output[:] = [new if o == old else o for o in node.output]
    for v in list(graph.input) + list(graph.output):
        if v.name == old:
            v.name = new


def transformers_js(conformance):
    m = onnx.load(conformance / "hf-clipvision-tiny-torchscript-opset14.onnx")
    set_dims(m.graph.input[0], ["batch_size", "num_channels", "height", "width"])
    return m


def immich(conformance):
    m = onnx.load(conformance / "openclip-tiny-quickgelu-torchscript-opset17.onnx")
    g = m.graph
    rename(g, g.input[0].name, "image")
    set_dims(g.input[0], [1, 3, 224, 224])
    raw = g.output[0].name
    dim = g.output[0].type.tensor_type.shape.dim[1].dim_value
    # F.normalize(x, dim=-1) as torch.onnx (opset 17) writes it.
    g.node.extend([
        helper.make_node("ReduceL2", [raw], ["norm"], axes=[-1], keepdims=1),
        helper.make_node("Constant", [], ["eps"], value=helper.make_tensor("eps", TensorProto.FLOAT, [], [1e-12])),
        helper.make_node("Clip", ["norm", "eps"], ["norm_clipped"]),
        helper.make_node("Shape", [raw], ["raw_shape"]),
        helper.make_node("Expand", ["norm_clipped", "raw_shape"], ["norm_expanded"]),
        helper.make_node("Div", [raw, "norm_expanded"], ["embedding"]),
    ])
    del g.output[:]
    g.output.append(helper.make_tensor_value_info("embedding", TensorProto.FLOAT, [1, dim]))
    del g.value_info[:]
    return m


def main():
    conformance, out = Path(sys.argv[1]), Path(sys.argv[2])
    out.mkdir(parents=True, exist_ok=True)
    pixels = np.fromfile(conformance / "grid-640x240.preprocessed.f32le", dtype="<f4").reshape(1, 3, 224, 224)
    reference = {}
    for name, make in [("transformers-js-vision_model.onnx", transformers_js), ("immich-visual-model.onnx", immich)]:
        model = make(conformance)
        onnx.checker.check_model(model)
        onnx.save(model, out / name)
        session = onnxruntime.InferenceSession(str(out / name), providers=["CPUExecutionProvider"])
        first = session.get_outputs()[0].name
        embedding = session.run([first], {session.get_inputs()[0].name: pixels})[0][0]
        reference[name] = {
            "input": session.get_inputs()[0].name,
            "output": first,
            "embedding": [float(v) for v in embedding],
        }
    quantized = "transformers-js-vision_model_quantized.onnx"
    quantize_dynamic(out / "transformers-js-vision_model.onnx", out / quantized, weight_type=QuantType.QUInt8)
    session = onnxruntime.InferenceSession(str(out / quantized), providers=["CPUExecutionProvider"])
    reference[quantized] = {
        "input": session.get_inputs()[0].name,
        "output": session.get_outputs()[0].name,
        "embedding": [float(v) for v in session.run(["image_embeds"], {"pixel_values": pixels})[0][0]],
    }
    (out / "reference.json").write_text(json.dumps(reference, indent=1))


if __name__ == "__main__":
    main()
