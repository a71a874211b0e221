"""The one export sequence every kind of network in the zoo runs, in a staging folder:

    FP32 ONNX, checked against PyTorch -> FP16 -> both evaluated -> each INT8 candidate
    quantized, evaluated and gated against FP32 -> the best one that passes -> latency ->
    cards -> published by rename

`ExportSequence.run` is that sequence. A kind of network subclasses it, declares which files it
produces (`precisions`, e.g. ("fp32",)) and what its gate judges (`gated`), and says only what is
its own: how it exports and evaluates its float files (`export_float`, `evaluate_float`), how a
candidate is calibrated and quantized (`prepare_int8`, `quantize_candidate`), evaluated and
gated (`evaluate_candidate`, `gate`), compared with its PyTorch model (`compare`), timed
(`latency`), described (`final_card`), published (`publish`) and reported (`report`). A kind
without INT8 skips the candidates; a kind gated as a whole (GATE_EXPORT) is judged after its
evaluation and publishes nothing when refused.

export.zoo.ClassExport is the keypoint kind, export.segmentation.SegExport the segmentation kind,
export.turns.TurnExport the turn kind (FP32 only, gated on the keypoint AP its turns give).
"""
from __future__ import annotations

import os
import shutil
import sys
from pathlib import Path

from tqdm import tqdm

from edgemap.model_card import PRECISIONS, card_path, write_card
from export.latency import machine_description
from export.quantize import inspect_qdq

FP16_EXPORT = {"fp16": "onnxruntime.transformers.float16.convert_float_to_float16(keep_io_types=True)"}
FP16_NOTES = ["input and output stay float32; feed it exactly as the FP32 model"]
NOT_SYMMETRIC = "non-zero zero points (not symmetric)"
FLOAT_BIASES = "float32 initializers (quantize_static QuantizeBias False; export.graph_passes.float_biases)"

# What a kind's gate judges (ExportSequence.gated):
GATE_INT8 = "int8"      # each INT8 candidate against the FP32 file; refused: the float files go out without INT8
GATE_EXPORT = "export"  # the export as a whole, by what it does to the models it serves; refused: nothing goes out


def int8_quantization(best: dict) -> dict:
    """The INT8 card's `quantization`: the chosen candidate's settings, the QDQ form, its graph
    and its gate."""
    gate = best["gate"].to_dict() if hasattr(best["gate"], "to_dict") else best["gate"]
    return {**best["candidate"], "format": "QDQ", "per_channel": True, "activations": "int8 symmetric",
            "weights": "int8 symmetric", "preprocess": "onnxruntime.quantization.quant_pre_process",
            "graph": best["qdq"], "gate": gate,
            "tensorrt": "explicit quantization: trtexec --int8 --fp16, no calibration cache",
            "biases": FLOAT_BIASES}


def precision_fields(precision: str, best: dict | None) -> tuple[dict | None, dict, list[str]]:
    """(quantization, extra export fields, notes) of a card of `precision`."""
    if precision == "fp16":
        return None, dict(FP16_EXPORT), list(FP16_NOTES)
    if precision == "int8":
        return int8_quantization(best), {}, []
    return None, {}, []


def _loud(message: str) -> None:
    bar = "!" * min(100, len(message) + 4)
    print(f"\n{bar}\n! {message}\n{bar}\n", file=sys.stderr)


def gate_verdict(gate) -> tuple[bool, str]:
    """(passed, reason) of a gate result: export.gate.GateResult or a dict with those keys."""
    if isinstance(gate, dict):
        return bool(gate["passed"]), str(gate["reason"])
    return bool(gate.passed), str(gate.reason)


class ExportSequence:
    """The sequence (module docstring). Subclasses set `stage`, `cfg`, `label`, `score_key`
    (the evaluation metric the best INT8 candidate is chosen by) and `score_name`, declare
    `precisions` and `gated` where they differ from the defaults, and implement the hooks."""

    stage: Path
    cfg: dict
    label: str
    score_key: str
    score_name: str
    precisions: tuple[str, ...] = PRECISIONS  # the files the kind produces; "int8" runs the candidates
    gated: str | None = GATE_INT8  # what `gate` judges (GATE_INT8, GATE_EXPORT), or None: no gate

    def __init_subclass__(cls, **kwargs):
        super().__init_subclass__(**kwargs)
        if "fp32" not in cls.precisions or set(cls.precisions) - set(PRECISIONS):
            raise TypeError(f"{cls.__name__}.precisions: {cls.precisions!r} must hold fp32 and only {PRECISIONS}")
        if cls.gated not in (GATE_INT8, GATE_EXPORT, None):
            raise TypeError(f"{cls.__name__}.gated: {cls.gated!r} is not {GATE_INT8!r}, {GATE_EXPORT!r} or None")
        # INT8 goes out only through its gate, and that gate has nothing to judge without INT8.
        if ("int8" in cls.precisions) != (cls.gated == GATE_INT8):
            raise TypeError(f"{cls.__name__}: a kind produces int8 exactly when it is gated {GATE_INT8!r}")

    # ------------------------------------------------------------ hooks
    def int8_candidates(self) -> list:
        raise NotImplementedError

    def int8_path(self) -> Path:
        """Where the chosen INT8 model goes in the staging folder."""
        raise NotImplementedError

    def export_float(self, step) -> tuple[dict, dict]:
        """The kind's float files (fp32, and fp16 where `precisions` has it) in the staging folder,
        and their comparison with PyTorch, both by precision."""
        raise NotImplementedError

    def evaluate_float(self, files: dict, step) -> dict:
        raise NotImplementedError

    def prepare_int8(self, files: dict, candidates: list) -> None:
        """Calibration data and sources before the first candidate."""

    def quantize_candidate(self, i: int, cand: dict, path: Path, step) -> tuple[dict, object] | None:
        """Quantize candidate i into `path`: (its card settings, the PyTorch model to compare
        it with), or None when it is skipped (having stepped the progress bar itself)."""
        raise NotImplementedError

    def candidate_label(self, quant: dict) -> str:
        return str(quant["calibrate"])

    def evaluate_candidate(self, path: Path, quant: dict) -> dict:
        raise NotImplementedError

    def gate(self, reference: dict, candidate: dict):
        """GATE_INT8: an INT8 candidate's metrics against FP32's. GATE_EXPORT: the served models'
        metrics with this export against without it (`gate_inputs`). export.gate.GateResult or a
        dict with `passed` and `reason`."""
        raise NotImplementedError

    def gate_inputs(self, metrics: dict) -> tuple[dict, dict]:
        """GATE_EXPORT: (reference, candidate) for `gate`, from what `evaluate_float` measured."""
        raise NotImplementedError

    def compare(self, reference, path: Path) -> dict:
        raise NotImplementedError

    def candidate_summary(self, tried: dict) -> dict:
        raise NotImplementedError

    def refusal(self, reason: str) -> str:
        """The line announced loudly when the gate refuses."""
        raise NotImplementedError

    def install_int8(self, best: dict, path: Path) -> None:
        os.replace(best["file"], path)

    def latency(self, path: Path) -> dict:
        raise NotImplementedError

    def after_latency(self, files: dict, metrics: dict, machine: dict) -> None:
        """Anything measured once the models are chosen (the keypoint kind: its turn model)."""

    def other_cards(self, machine: dict) -> dict[Path, dict]:
        """Cards of models this kind does not export but whose metrics it changes, by their path
        in the staging folder, written with its own (the turn kind added to a zoo: the keypoint
        cards measured with its turns); `publish` moves them."""
        return {}

    def final_card(self, precision: str, path: Path, *, metrics: dict, check: dict, latency: dict, machine: dict,
                   quantization: dict | None, extra_export: dict, notes: list, zoo: dict) -> dict:
        raise NotImplementedError

    def publish(self, files: dict) -> None:
        raise NotImplementedError

    def report(self, published: list, metrics: dict, checks: dict, latency: dict, machine: dict,
               status: dict | None) -> dict:
        """What `run` returns. `status` is the gate's verdict: the cards' `zoo.int8` (GATE_INT8),
        {"published", "reason"} (GATE_EXPORT; refused: `published`, `latency` and `machine` are
        empty, nothing was published), None without a gate."""
        raise NotImplementedError

    # ------------------------------------------------------------ the sequence
    def run(self, progress: bool = True) -> dict:
        candidates = list(self.int8_candidates()) if "int8" in self.precisions else []
        shutil.rmtree(self.stage, ignore_errors=True)
        self.stage.mkdir(parents=True)
        bar = tqdm(total=4 + 2 * len(candidates), desc=self.label, disable=not progress, leave=False)

        def step(what: str, n: int = 1):
            bar.set_postfix_str(what)
            bar.update(n)

        files, checks = self.export_float(step)
        metrics = self.evaluate_float(files, step)
        best, status = None, None
        if self.gated == GATE_INT8:
            best, status = self.int8_step(files, metrics, checks, candidates, step)
        elif self.gated == GATE_EXPORT:
            passed, reason = gate_verdict(self.gate(*self.gate_inputs(metrics)))
            status = {"published": passed, "reason": reason}
            if not passed:
                bar.close()
                shutil.rmtree(self.stage, ignore_errors=True)
                _loud(self.refusal(reason))
                return self.report([], metrics, checks, {}, {}, status)

        machine = machine_description(int(self.cfg["latency"]["threads"]))
        latency = {p: self.latency(f) for p, f in files.items()}
        step("measured latency")
        published = [p for p in PRECISIONS if p in files]
        self.after_latency(files, metrics, machine)
        zoo = {"published": published, **({"int8": status} if self.gated == GATE_INT8 else {})}
        for p, f in files.items():
            quant, extra, notes = precision_fields(p, best)
            card = self.final_card(p, f, metrics=metrics[p], check=checks[p], latency=latency[p], machine=machine,
                                   quantization=quant, extra_export=extra, notes=notes, zoo=zoo)
            write_card(card_path(f), card)
        for path, card in self.other_cards(machine).items():
            write_card(path, card)
        step("cards written")
        self.publish(files)
        bar.close()
        return self.report(published, metrics, checks, latency, machine, status)

    def int8_step(self, files: dict, metrics: dict, checks: dict, candidates: list, step) -> tuple[dict | None, dict]:
        """The INT8 candidates tried and the best eligible one installed into `files` (with its
        metrics and check); (best or None, the cards' `zoo.int8`)."""
        self.prepare_int8(files, candidates)
        tried = self.try_candidates(candidates, metrics, step)
        best, status = self.choose_int8(tried)
        if best is not None:
            files["int8"] = self.int8_path()
            self.install_int8(best, files["int8"])
            metrics["int8"], checks["int8"] = best["metrics"], best["check"]
        for t in tried:
            t["file"].unlink(missing_ok=True)
        return best, status

    def try_candidates(self, candidates: list, metrics: dict, step) -> list[dict]:
        """Every INT8 candidate quantized, evaluated, gated against FP32 and compared with its
        PyTorch model. Eligible: passes the gate with every zero point 0 (TensorRT's symmetric INT8)."""
        tried = []
        for i, cand in enumerate(candidates):
            path = self.stage / f"int8_candidate{i}.onnx"
            job = self.quantize_candidate(i, cand, path, step)
            if job is None:
                continue
            quant, reference = job
            qdq = inspect_qdq(path)
            label = self.candidate_label(quant)
            step(f"quantized {label}")
            m = self.evaluate_candidate(path, quant)
            gate = self.gate(metrics["fp32"], m)
            passed, reason = gate_verdict(gate)
            ok_zp = qdq["zero_points"]["nonzero"] == 0
            tried.append({"file": path, "candidate": quant, "metrics": m, "gate": gate, "qdq": qdq,
                          "check": self.compare(reference, path), "eligible": passed and ok_zp,
                          "reason": reason if ok_zp else NOT_SYMMETRIC})
            step(f"evaluated int8 {label}: {self.score_name} {m[self.score_key]:.4f}")
        return tried

    def choose_int8(self, tried: list[dict]) -> tuple[dict | None, dict]:
        """The eligible candidate with the best score, and the cards' `zoo.int8`; when none is
        eligible, the reason of the closest one, announced loudly."""
        eligible = [t for t in tried if t["eligible"]]
        best = max(eligible, key=lambda t: t["metrics"][self.score_key]) if eligible else None
        summary = [self.candidate_summary(t) for t in tried]
        if best is None:
            closest = max(tried, key=lambda t: t["metrics"][self.score_key]) if tried else None
            status = {"published": False, "reason": closest["reason"] if closest else "no INT8 candidates configured",
                      "candidates": summary}
            _loud(self.refusal(status["reason"]))
            return None, status
        return best, {"published": True, "reason": best["reason"], "chosen": best["candidate"], "candidates": summary}
