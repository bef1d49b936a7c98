// The moca3d serve page: a photo, boxes drawn with a mouse or a finger (or a detector's COCO list), optional K,
// then POST /v1/predict and draw what comes back. Plain JS, no build step, nothing fetched from outside.
"use strict";

// draw.py's palette, so that the page and `moca3d predict`'s overlays colour box k alike.
const PALETTE = ["#ff4646", "#3cc8ff", "#ffd200", "#50e664", "#ff78e6", "#ff9628", "#9682ff", "#00e6c8",
                 "#d2ff5a", "#ffffff"];
// The 12 edges of the Omni3D vertex order that the rectified cuboid's corners_px come in, its 6 faces and
// each face's opposite (geometry/corners.py FACES, draw.py OPPOSITE_FACE): drawn as `predict`'s overlays are,
// the face nearest the camera solid and shaded, the far face dashed.
const EDGES = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]];
const FACES = [[0, 1, 2, 3], [3, 2, 6, 7], [0, 1, 5, 4], [0, 3, 7, 4], [1, 2, 6, 5], [4, 5, 6, 7]];
const OPPOSITE_FACE = [5, 2, 1, 4, 3, 0];
const EXAMPLE = "/static/example.json";     // a picture the package ships, with its boxes and camera

const $ = (id) => document.getElementById(id);
const canvas = $("canvas");
const ctx = canvas.getContext("2d");
const state = { file: null, image: null, boxes: [], meta: null, drag: null, answer: null };

function colour(k) { return PALETTE[k % PALETTE.length]; }

function setStatus(text, isError) {
  $("status").textContent = text;
  $("status").classList.toggle("error", Boolean(isError));
}

// Canvas pixels are image pixels; the pointer is in CSS pixels of the (possibly scaled) canvas.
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

function nearestFace(cuboid) {
  const z = cuboid.corners_cam_m.map((p) => p[2]);
  const mean = FACES.map((f) => f.reduce((s, v) => s + z[v], 0) / 4);
  return mean.indexOf(Math.min(...mean));
}

function drawResult(result, k) {
  if (!result.valid) return;
  const cub = result.cuboid.corners_px;
  const near = FACES[nearestFace(result.cuboid)], far = FACES[OPPOSITE_FACE[nearestFace(result.cuboid)]];
  ctx.save();
  ctx.strokeStyle = colour(k);
  ctx.fillStyle = colour(k);
  ctx.globalAlpha = 0.18;
  ctx.beginPath();
  near.forEach((v, i) => (i ? ctx.lineTo(cub[v][0], cub[v][1]) : ctx.moveTo(cub[v][0], cub[v][1])));
  ctx.closePath();
  ctx.fill();
  ctx.globalAlpha = 1;
  ctx.lineWidth = 2 * lineWidth();
  for (const [a, b] of EDGES) {
    const onFar = far.includes(a) && far.includes(b);
    ctx.setLineDash(onFar ? [6, 5] : []);
    ctx.globalAlpha = onFar ? 0.7 : 1;
    ctx.beginPath();
    ctx.moveTo(cub[a][0], cub[a][1]);
    ctx.lineTo(cub[b][0], cub[b][1]);
    ctx.stroke();
  }
  ctx.setLineDash([]);
  ctx.globalAlpha = 1;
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

// Any change to the photo or its boxes makes the last answer stale: its table, drawing and download go.
function changed() {
  state.answer = null;
  $("results").hidden = true;
  $("download").hidden = true;
  $("camera-note").textContent = "";
  listBoxes();
  redraw();
}

// A new photo replaces everything at once, so that a picture the browser cannot show leaves nothing of
// the previous one (photo, boxes, results) behind.
function reset() {
  Object.assign(state, { file: null, image: null, boxes: [], meta: null, drag: null });
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  changed();
}

function loadFile(file, then) {
  if (!file) return;
  reset();
  const url = URL.createObjectURL(file);
  const img = new Image();
  img.onload = () => {
    state.file = file;
    state.image = img;
    canvas.width = img.naturalWidth;
    canvas.height = img.naturalHeight;
    setStatus(`${file.name}: ${img.naturalWidth} x ${img.naturalHeight}. Drag a box around an object.`);
    changed();
    if (then) then();
  };
  img.onerror = () => setStatus(`${file.name}: not a picture this browser can show; choose another`, true);
  img.src = url;
}

// Pointer events: a mouse, a pen or a finger (the canvas takes no touch scrolling: touch-action none).
canvas.addEventListener("pointerdown", (e) => {
  if (!state.image) return;
  canvas.setPointerCapture(e.pointerId);
  const [x, y] = imagePoint(e);
  state.drag = [x, y, x, y];
  state.start = [x, y];
});
canvas.addEventListener("pointermove", (e) => {
  if (!state.drag) return;
  const [x, y] = imagePoint(e);
  const [x0, y0] = state.start;
  state.drag = [Math.min(x0, x), Math.min(y0, y), Math.max(x0, x), Math.max(y0, y)];
  redraw();
});
canvas.addEventListener("pointerup", () => {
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

// A detector's boxes, clipped to the picture as the server would (one past the edge is clipped, one
// wholly outside left out), so that what is drawn is what is sent.
function takeDetections(dets) {
  const W = canvas.width, H = canvas.height;
  const boxes = [], meta = [];
  let clipped = 0, outside = 0;
  for (const d of dets) {
    if (!d || !Array.isArray(d.bbox) || d.bbox.length !== 4 || !d.bbox.every(Number.isFinite)) continue;
    const [x, y, w, h] = d.bbox;
    const b = [Math.max(0, x), Math.max(0, y), Math.min(W, x + w), Math.min(H, y + h)];
    if (!(b[2] > b[0] && b[3] > b[1])) { outside += 1; continue; }
    if (b[0] !== x || b[1] !== y || b[2] !== x + w || b[3] !== y + h) clipped += 1;
    boxes.push(b);
    meta.push(d);
  }
  state.boxes = boxes;
  state.meta = meta;
  changed();
  setStatus(`${boxes.length} detection(s) taken` + (clipped ? `, ${clipped} clipped to the picture` : "")
            + (outside ? `, ${outside} outside it left out` : "") + ".");
}

$("use-detections").onclick = () => {
  if (!state.image) { setStatus("detections: choose a photo first", true); return; }
  let dets;
  try {
    dets = JSON.parse($("detections").value);
    if (!Array.isArray(dets)) throw new Error("expected a list");
  } catch (err) {
    setStatus(`detections: not a JSON list (${err.message})`, true);
    return;
  }
  takeDetections(dets);
};

$("example").onclick = async () => {
  try {
    const about = await (await fetch(EXAMPLE)).json();
    const blob = await (await fetch(`/static/${about.image}`)).blob();
    const file = new File([blob], about.image, { type: blob.type || "image/jpeg" });
    loadFile(file, () => {
      const K = about.K;
      [["fx", K[0][0]], ["fy", K[1][1]], ["cx", K[0][2]], ["cy", K[1][2]]].forEach(([id, v]) => { $(id).value = v; });
      $("detections").value = JSON.stringify(about.detections);
      takeDetections(about.detections);
      setStatus(`The example: ${about.detections.length} boxes and its camera. Press Predict.`);
    });
  } catch (err) {
    setStatus(`example: cannot load it (${err.message})`, true);
  }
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
    // Each centre coordinate on its own line: the table fits a phone's width.
    const cells = [`#${k}`, c && c.dimensions_m[0], c && c.dimensions_m[1], c && c.dimensions_m[2], distance,
                   c ? c.center_cam_m.map((v) => fmt(v)).join(",\n") : "no finite output"];
    cells.forEach((v, i) => {
      const td = document.createElement("td");
      td.textContent = i === 0 || i === 5 ? v : fmt(v);
      if (i === 0) { td.className = "swatch"; td.style.color = colour(k) === "#ffffff" ? "#000" : colour(k); }
      if (i === 5) td.className = "centre";
      row.append(td);
    });
    if (r.clipped) row.title = "the box ran past the picture's edge and was clipped to it";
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
    if (state.meta) answer.results.forEach((r) => Object.assign(r, { detection: state.meta[r.index] }));
    state.answer = answer;
    redraw();
    showTable(answer);
    setStatus(`${answer.results.length} cuboid(s).`);
    // One column (a phone): the picture is below the controls, so bring it into view.
    if (window.matchMedia("(max-width: 899px)").matches) canvas.scrollIntoView({ block: "start" });
  } catch (err) {
    changed();            // an error leaves no earlier answer standing beside it
    setStatus(`error: ${err.message}`, true);
  } finally {
    $("predict").disabled = false;
  }
};
