// The moca3d serve page: a photo, boxes drawn with the mouse (or a detector's COCO list), optional K,
// then POST /v1/predict and draw what comes back. Plain JS, no build step, nothing fetched from outside.
"use strict";

// draw.py's palette, so that the page and `moca3d predict`'s overlays colour box k alike.
const PALETTE = ["#ff4646", "#3cc8ff", "#ffd200", "#50e664", "#ff78e6", "#ff9628", "#9682ff", "#00e6c8",
                 "#d2ff5a", "#ffffff"];
// The 12 edges of the Omni3D vertex order that the rectified cuboid's corners_px come in.
const EDGES = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]];

const $ = (id) => document.getElementById(id);
const canvas = $("canvas");
const ctx = canvas.getContext("2d");
const state = { file: null, image: null, boxes: [], meta: null, drag: null, answer: null };

function colour(k) { return PALETTE[k % PALETTE.length]; }

function setStatus(text, isError) {
  $("status").textContent = text;
  $("status").classList.toggle("error", Boolean(isError));
}

// Canvas pixels are image pixels; the mouse is in CSS pixels of the (possibly scaled) canvas.
function imagePoint(event) {
  const r = canvas.getBoundingClientRect();
  const x = (event.clientX - r.left) * canvas.width / r.width;
  const y = (event.clientY - r.top) * canvas.height / r.height;
  return [Math.min(Math.max(x, 0), canvas.width), Math.min(Math.max(y, 0), canvas.height)];
}

function lineWidth() { return Math.max(1, Math.round(Math.max(canvas.width, canvas.height) / 500)); }

function drawBox(box, k, dashed) {
  ctx.save();
  ctx.strokeStyle = colour(k);
  ctx.lineWidth = lineWidth();
  ctx.setLineDash(dashed ? [6, 4] : []);
  ctx.strokeRect(box[0], box[1], box[2] - box[0], box[3] - box[1]);
  ctx.fillStyle = colour(k);
  ctx.font = `${10 + 4 * lineWidth()}px sans-serif`;
  ctx.fillText(`#${k}`, box[0] + 3, box[1] > 20 ? box[1] - 4 : box[3] + 16);
  ctx.restore();
}

function drawResult(result, k) {
  if (!result.valid) return;
  const cub = result.cuboid.corners_px;
  ctx.save();
  ctx.strokeStyle = colour(k);
  ctx.lineWidth = 2 * lineWidth();
  ctx.beginPath();
  for (const [a, b] of EDGES) {
    ctx.moveTo(cub[a][0], cub[a][1]);
    ctx.lineTo(cub[b][0], cub[b][1]);
  }
  ctx.stroke();
  // The network's own corners, numbered in MoCA3D's canonical order (bottom 4 by u, then top 4 by u).
  ctx.font = `bold ${10 + 3 * lineWidth()}px sans-serif`;
  result.corners_px.forEach(([u, v], i) => {
    ctx.fillStyle = colour(k);
    ctx.beginPath();
    ctx.arc(u, v, 2 + lineWidth(), 0, 2 * Math.PI);
    ctx.fill();
    ctx.fillStyle = "#000";
    ctx.fillText(String(i), u + 5, v - 4);
    ctx.fillStyle = "#fff";
    ctx.fillText(String(i), u + 4, v - 5);
  });
  ctx.restore();
}

function redraw() {
  if (!state.image) return;
  ctx.drawImage(state.image, 0, 0);
  state.boxes.forEach((b, k) => drawBox(b, k, true));
  if (state.drag) drawBox(state.drag, state.boxes.length, false);
  if (state.answer) state.answer.results.forEach(drawResult);
}

function listBoxes() {
  const list = $("boxes");
  list.replaceChildren();
  state.boxes.forEach((b, k) => {
    const item = document.createElement("li");
    item.textContent = b.map((v) => v.toFixed(1)).join(", ");
    item.style.color = colour(k) === "#ffffff" ? "#000" : colour(k);
    item.dataset.box = JSON.stringify(b);
    const remove = document.createElement("button");
    remove.type = "button";
    remove.textContent = "remove";
    remove.onclick = () => { state.boxes.splice(k, 1); state.meta = null; changed(); };
    item.append(remove);
    list.append(item);
  });
  $("predict").disabled = !state.image || state.boxes.length === 0;
}

function changed() {
  state.answer = null;
  $("results").hidden = true;
  $("download").hidden = true;
  listBoxes();
  redraw();
}

function loadFile(file) {
  if (!file) return;
  const url = URL.createObjectURL(file);
  const img = new Image();
  img.onload = () => {
    state.file = file;
    state.image = img;
    state.boxes = [];
    state.meta = null;
    canvas.width = img.naturalWidth;
    canvas.height = img.naturalHeight;
    setStatus(`${file.name}: ${img.naturalWidth} x ${img.naturalHeight}. Drag a box around an object.`);
    changed();
  };
  img.onerror = () => setStatus(`${file.name}: this browser cannot show the picture`, true);
  img.src = url;
}

canvas.addEventListener("mousedown", (e) => {
  if (!state.image) return;
  const [x, y] = imagePoint(e);
  state.drag = [x, y, x, y];
  state.start = [x, y];
});
window.addEventListener("mousemove", (e) => {
  if (!state.drag) return;
  const [x, y] = imagePoint(e);
  const [x0, y0] = state.start;
  state.drag = [Math.min(x0, x), Math.min(y0, y), Math.max(x0, x), Math.max(y0, y)];
  redraw();
});
window.addEventListener("mouseup", () => {
  if (!state.drag) return;
  const b = state.drag;
  state.drag = null;
  if (b[2] - b[0] >= 2 && b[3] - b[1] >= 2) {
    state.boxes.push(b);
    state.meta = null;
  }
  changed();
});

$("file").addEventListener("change", (e) => loadFile(e.target.files[0]));
const drop = $("drop");
drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (e) => {
  e.preventDefault();
  drop.classList.remove("over");
  loadFile(e.dataTransfer.files[0]);
});
$("clear").onclick = () => { state.boxes = []; state.meta = null; changed(); };

$("use-detections").onclick = () => {
  let dets;
  try {
    dets = JSON.parse($("detections").value);
    if (!Array.isArray(dets)) throw new Error("expected a list");
  } catch (err) {
    setStatus(`detections: not a JSON list (${err.message})`, true);
    return;
  }
  const boxes = [], meta = [];
  for (const d of dets) {
    if (!d || !Array.isArray(d.bbox) || d.bbox.length !== 4) continue;
    const [x, y, w, h] = d.bbox.map(Number);
    boxes.push([x, y, x + w, y + h]);
    meta.push(d);
  }
  state.boxes = boxes;
  state.meta = meta;
  setStatus(`${boxes.length} detections taken.`);
  changed();
};

function intrinsics() {
  const v = ["fx", "fy", "cx", "cy"].map((id) => $(id).value.trim());
  if (v.every((s) => s === "")) return null;
  const [fx, fy, cx, cy] = v.map(Number);
  return [[fx, 0, cx], [0, fy, cy], [0, 0, 1]];
}

function fmt(x, digits = 3) { return x === null || x === undefined ? "—" : Number(x).toFixed(digits); }

function showTable(answer) {
  const body = $("results").querySelector("tbody");
  body.replaceChildren();
  answer.results.forEach((r, k) => {
    const row = document.createElement("tr");
    const c = r.valid ? r.cuboid : null;
    const distance = c ? Math.hypot(...c.center_cam_m) : null;
    const cells = [`#${k}`, r.valid ? "yes" : "no", c && c.dimensions_m[0], c && c.dimensions_m[1],
                   c && c.dimensions_m[2], distance, c ? c.center_cam_m.map((v) => fmt(v)).join(", ") : "—"];
    cells.forEach((v, i) => {
      const td = document.createElement("td");
      td.textContent = i === 0 || i === 1 || i === 6 ? v : fmt(v);
      if (i === 0) { td.className = "swatch"; td.style.color = colour(k) === "#ffffff" ? "#000" : colour(k); }
      row.append(td);
    });
    body.append(row);
  });
  $("results").hidden = false;
  $("camera-note").textContent = answer.K_assumed
    ? `No K given: MoCA3D's virtual camera f = ${fmt(answer.K[1][1], 1)} px was assumed; sizes and distances hold for it.`
    : "Metric sizes and distances for the K given.";
  const link = $("download");
  link.href = URL.createObjectURL(new Blob([JSON.stringify(answer, null, 1)], { type: "application/json" }));
  link.hidden = false;
}

$("predict").onclick = async () => {
  const form = new FormData();
  form.append("image", state.file, state.file.name);
  form.append("boxes", JSON.stringify(state.boxes));
  const K = intrinsics();
  if (K) form.append("K", JSON.stringify(K));
  const headers = {};
  const token = $("token").value.trim();
  if (token) headers.Authorization = `Bearer ${token}`;
  $("predict").disabled = true;
  setStatus("Predicting…");
  try {
    const response = await fetch("/v1/predict", { method: "POST", body: form, headers });
    const answer = await response.json();
    if (!response.ok) throw new Error(answer.error || `HTTP ${response.status}`);
    if (state.meta) answer.results.forEach((r, i) => Object.assign(r, { detection: state.meta[i] }));
    state.answer = answer;
    redraw();
    showTable(answer);
    setStatus(`${answer.results.length} cuboid(s).`);
  } catch (err) {
    setStatus(`error: ${err.message}`, true);
  } finally {
    $("predict").disabled = false;
  }
};
