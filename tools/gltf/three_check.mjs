// Loads each file named with three.js's GLTFLoader (npm `three`), as a browser or a game
// built on three.js would, and prints one JSON line per file: its bones, and per animation
// clip its duration, track count, the interpolation of every track (by three's constant
// name), key counts and distinct key times. Used by tests/it/gltf.rs.
//   node tools/gltf/three_check.mjs OUT.glb [MORE.gltf ...]
import { readFile } from 'node:fs/promises';
import * as THREE from 'three';
import { GLTFLoader } from 'three/examples/jsm/loaders/GLTFLoader.js';

// Node has no ProgressEvent, which three's FileLoader fires while it reads a `data:` URI
// (a .gltf's embedded buffer); nothing else of the browser is needed (koma writes no images).
globalThis.ProgressEvent ??= class ProgressEvent extends Event {
  constructor(type, init = {}) {
    super(type);
    Object.assign(this, init);
  }
};

const names = {
  [THREE.InterpolateDiscrete]: 'InterpolateDiscrete',
  [THREE.InterpolateLinear]: 'InterpolateLinear',
  [THREE.InterpolateSmooth]: 'InterpolateSmooth',
};

for (const file of process.argv.slice(2)) {
  const buf = await readFile(file);
  const data = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
  const gltf = await new GLTFLoader().parseAsync(data, '');
  const bones = [];
  let skinned = 0;
  gltf.scene.traverse((o) => {
    if (o.isBone) bones.push(o.name);
    if (o.isSkinnedMesh) skinned += 1;
  });
  const clips = gltf.animations.map((clip) => {
    const interpolations = {};
    const times = new Set();
    let keys = 0;
    for (const t of clip.tracks) {
      const n = names[t.getInterpolation()] ?? String(t.getInterpolation());
      interpolations[n] = (interpolations[n] ?? 0) + 1;
      keys += t.times.length;
      for (const x of t.times) times.add(x);
    }
    return {
      name: clip.name,
      duration: clip.duration,
      tracks: clip.tracks.length,
      interpolations,
      keys,
      key_times: times.size,
      valid: clip.validate(),
    };
  });
  console.log(JSON.stringify({ file, three: THREE.REVISION, bones, skinned_meshes: skinned, clips }));
}
