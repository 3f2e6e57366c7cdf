// What a drop (or a file picker) holds, and how it becomes uploads: every motion file is one
// upload, and each .amc travels with the .asf skeleton that belongs to it.

const MOTION_EXTENSIONS = new Set(["bvh", "amc", "c3d", "npz", "json", "zip"]);

/** The lower-case extension of a file name, without the dot ("" when none). */
export function extension(name) {
  const dot = name.lastIndexOf(".");
  return dot > 0 ? name.slice(dot + 1).toLowerCase() : "";
}

function dirname(path) {
  const slash = path.lastIndexOf("/");
  return slash >= 0 ? path.slice(0, slash) : "";
}

function stem(name) {
  const base = name.slice(name.lastIndexOf("/") + 1);
  const dot = base.lastIndexOf(".");
  return dot > 0 ? base.slice(0, dot) : base;
}

function readEntries(reader) {
  return new Promise((resolve, reject) => reader.readEntries(resolve, reject));
}

function entryFile(entry) {
  return new Promise((resolve, reject) => entry.file(resolve, reject));
}

async function walk(entry, out) {
  if (entry.isFile) {
    const file = await entryFile(entry);
    out.push({ file, path: entry.fullPath.replace(/^\//, "") });
  } else if (entry.isDirectory) {
    const reader = entry.createReader();
    // readEntries answers in batches (100 in Chromium) until it returns an empty one.
    for (let batch = await readEntries(reader); batch.length; batch = await readEntries(reader)) {
      for (const child of batch) await walk(child, out);
    }
  }
}

/**
 * Every file of a drop, folders walked recursively.
 * @param {DataTransfer} dataTransfer
 * @returns {Promise<{file: File, path: string}[]>} `path` is relative to the drop.
 */
export async function filesFromDrop(dataTransfer) {
  const entries = [];
  for (const item of dataTransfer.items ?? []) {
    if (item.kind !== "file") continue;
    const entry = item.webkitGetAsEntry?.();
    if (entry) entries.push(entry);
  }
  if (!entries.length) {
    return Array.from(dataTransfer.files ?? [], (file) => ({ file, path: file.name }));
  }
  const out = [];
  for (const entry of entries) await walk(entry, out);
  return out;
}

/** Files of an `<input type=file>` (with `webkitdirectory`, paths are relative to the folder). */
export function filesFromInput(input) {
  return Array.from(input.files ?? [], (file) => ({
    file,
    path: file.webkitRelativePath || file.name,
  }));
}

/**
 * The ASF of an AMC: the only .asf of its folder, else the .asf whose name is the longest
 * prefix of the AMC's ("HDM_bd.asf" for "HDM_bd_kick_001.amc", "86.asf" for "86_01.amc"),
 * else the only .asf of the whole drop.
 */
function skeletonFor(amc, asfs) {
  const sameFolder = asfs.filter((a) => dirname(a.path) === dirname(amc.path));
  if (sameFolder.length === 1) return sameFolder[0];
  const name = stem(amc.path).toLowerCase();
  let best = null;
  for (const asf of asfs) {
    const prefix = stem(asf.path).toLowerCase();
    const fits =
      name === prefix || (name.startsWith(prefix) && /[^a-z0-9]/.test(name[prefix.length]));
    if (fits && (!best || prefix.length > stem(best.path).length)) best = asf;
  }
  if (best) return best;
  return asfs.length === 1 ? asfs[0] : null;
}

/**
 * Plan the uploads of a set of files.
 * @param {{file: File, path: string}[]} files
 * @returns {{uploads: {file: File, path: string, skeleton: File|null, skeletonPath: string|null,
 *   problem: string|null}[], skipped: {path: string, reason: string}[]}}
 *   An upload with `problem` set is shown but not sent.
 */
export function planUploads(files) {
  const asfs = files.filter((f) => extension(f.file.name) === "asf");
  const uploads = [];
  const skipped = [];
  for (const entry of files) {
    const ext = extension(entry.file.name);
    if (ext === "asf") continue;
    if (entry.file.name.startsWith(".") || !MOTION_EXTENSIONS.has(ext)) {
      skipped.push({ path: entry.path, reason: "not a motion file" });
      continue;
    }
    const upload = { ...entry, skeleton: null, skeletonPath: null, problem: null };
    if (ext === "amc") {
      const asf = skeletonFor(entry, asfs);
      if (asf) {
        upload.skeleton = asf.file;
        upload.skeletonPath = asf.path;
      } else {
        upload.problem = asfs.length
          ? "several .asf files and none belongs to this AMC by folder or name: drop its .asf with it"
          : "an AMC needs its skeleton: drop the .asf together with it";
      }
    }
    uploads.push(upload);
  }
  const used = new Set(uploads.map((u) => u.skeletonPath));
  for (const asf of asfs) {
    if (!used.has(asf.path)) skipped.push({ path: asf.path, reason: "skeleton without an AMC" });
  }
  uploads.sort((a, b) => a.path.localeCompare(b.path));
  return { uploads, skipped };
}

/** The folder holding a file, as a label guess ("walk" for "bvh/walk/x.bvh"), or "". */
export function folderLabel(path) {
  const folder = dirname(path);
  return folder.slice(folder.lastIndexOf("/") + 1);
}
