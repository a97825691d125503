"""The ground side of learning: the WDR network, its targets and losses, training, and the frozen
ONNX artifact (docs/design.md). Imports flightpose; flightpose never imports this package.

    export.backbones   create_backbone(name, width) -> C3, C4, C5 (darknet53, darknet_lite, mobilenetv2)
    export.network     WDRNet (FPN P3–P7 + shared head), decode, DeployModel (the exported graph)
    export.targets     assign_targets: ensemble-aware sampling through flightpose.estimate.quotas.level_quotas
    export.losses      sigmoid_focal_loss, ray_projection_loss (3D), pixel_loss (2D ablation)
    export.augment     one affine warp with the pose re-fitted by EPnP; photometric augmentation
    export.data        build_cache (one-time decode + warp to the internal camera), TrainBatches
    export.train_config TrainConfig (the training TOML's keys), load_config, Run
    export.train       main(argv): `flightpose train --config FILE [--resume] [--out DIR]`
    export.onnx_export main(argv): `flightpose export CKPT --out M.onnx [--int8 --calib DIR]`;
                       build_test_model(path, input_size, seed) for other components' tests
    export.quantize    onnxruntime static QDQ quantization calibrated on dataset images
"""
