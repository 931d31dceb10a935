// Reads a .glb with three.js's GLTFLoader (the viewer's node_modules) and prints what a three.js app sees:
// usage: node threejs_load.mjs THREE_DIR FILE.glb TIME_S
import fs from 'fs';
import path from 'path';
import { pathToFileURL } from 'url';

const [threeDir, file, time] = process.argv.slice(2);
const { GLTFLoader } = await import(pathToFileURL(path.join(threeDir, 'examples/jsm/loaders/GLTFLoader.js')));
const THREE = await import(pathToFileURL(path.join(threeDir, 'build/three.module.js')));
const buf = fs.readFileSync(file);
const data = buf.buffer.slice(buf.byteOffset, buf.byteOffset + buf.byteLength);
new GLTFLoader().parse(data, '', (gltf) => {
  let mesh;
  gltf.scene.traverse((o) => { if (o.isMesh) mesh = o; });
  const g = mesh.geometry;
  const clip = gltf.animations[0];
  const mixer = new THREE.AnimationMixer(gltf.scene);
  mixer.clipAction(clip).play();
  mixer.setTime(Number(time));
  const active = [...mesh.morphTargetInfluences.entries()].filter(([, w]) => w > 0);
  const [k] = active.length === 1 ? active[0] : [-1];
  const base = g.attributes.position;
  const delta = k >= 0 ? g.morphAttributes.position[k] : null;
  const vertex0 = [0, 1, 2].map((c) => base.array[c] + (delta ? delta.array[c] : 0));
  console.log(JSON.stringify({
    vertices: base.count,
    faces: g.index.count / 3,
    targets: g.morphAttributes.position.length,
    normalTargets: (g.morphAttributes.normal || []).length,
    names: Object.keys(mesh.morphTargetDictionary).length,
    clip: clip.name,
    duration: clip.duration,
    active,
    vertex0,
  }));
}, (err) => { console.error(String(err)); process.exit(1); });
