// SPDX-License-Identifier: GPL-3.0-or-later
//
// Flamenco job type "SH Probes Bake": bake an SH probe volume as N chunk tasks spread over the
// farm, then merge them in one task that waits for all of them. Every task runs the add-on's own
// command line inside Blender (blender -b -c sh_probes ...), exactly as a single machine would, so
// the merged volume is bit for bit the one-machine bake (docs/farm.md).
//
// Install: copy this file into the `scripts` folder next to the flamenco-manager executable and
// restart the Manager. Every worker needs Blender with the sh_probes extension enabled, and the
// .blend, the output folder and the parts folder on shared storage.

const JOB_TYPE = {
    label: "SH Probes Bake",
    description: "Bake an SH light-probe volume in chunks on several workers, then merge the chunks",
    settings: [
        { key: "volume", type: "string", required: true,
          eval: "C.active_object.name if C.active_object else ''",
          description: "Name of the SH probe volume object to bake (the active object when submitting)" },
        { key: "chunk_count", type: "int32", default: 8, required: true, propargs: { min: 1, max: 4096 },
          description: "Number of bake tasks; the result does not depend on it" },
        { key: "output_path", type: "string", subtype: "file_path", required: true,
          eval: "str(Path(abspath('//'), 'probes', Path(bpy.data.filepath).stem + '.exr'))",
          description: "Merged volume (.exr) on shared storage; the chunk parts go to a folder beside it" },
        { key: "bake_options", type: "string", required: false,
          description: "Further bake options, separated by spaces, e.g. --samples 256 --gradients analytic" },

        // Automatically evaluated settings:
        { key: "blendfile", type: "string", required: true, visible: "web",
          description: "Path of the Blend file to bake" },
    ],
};

// The part file name every sh_probes farm integration uses (sh_probes_addon.partition.part_file_name).
function partFileName(index, count) {
    const pad = (n) => String(n).padStart(4, "0");
    return `chunk_${pad(index)}_of_${pad(count)}.exr`;
}

function splitOptions(text) {
    return (text || "").split(/\s+/).filter((word) => word.length > 0);
}

function sh_probes(args) {
    return author.Command("exec", {
        exe: "{blender}",
        args: ["-b", "-c", "sh_probes"].concat(args),
    });
}

function compileJob(job) {
    const settings = job.settings;
    const count = settings.chunk_count;
    if (!(count >= 1)) {
        throw `chunk_count must be at least 1, got ${count}`;
    }
    if (!settings.volume) {
        throw "no probe volume given: select the volume object before submitting";
    }
    const output = settings.output_path;
    const partsDir = path.join(path.dirname(output), `${path.stem(output)}.parts`);
    const bakeOptions = ["--volume", settings.volume].concat(splitOptions(settings.bake_options));

    // Blender's Python creates the folders, so the job runs unchanged on Linux, macOS and Windows workers.
    const prepare = author.Task("create-parts-folder", "blender");
    prepare.addCommand(author.Command("exec", {
        exe: "{blender}",
        args: ["-b", "--factory-startup", "--python-expr",
               `import os; os.makedirs(${JSON.stringify(partsDir)}, exist_ok=True)`],
    }));
    job.addTask(prepare);

    const parts = [];
    const bakeTasks = [];
    for (let index = 0; index < count; index++) {
        const part = path.join(partsDir, partFileName(index, count));
        const task = author.Task(`bake-chunk-${index}-of-${count}`, "blender");
        task.addCommand(sh_probes(["bake", settings.blendfile].concat(
            bakeOptions, ["--part", `${index}/${count}`, "--out", part])));
        task.addDependency(prepare);
        job.addTask(task);
        parts.push(part);
        bakeTasks.push(task);
    }

    // The merge checks that every part belongs to this bake, then runs dilation on the whole grid.
    const merge = author.Task("merge-chunks", "blender");
    merge.addCommand(sh_probes(["merge"].concat(parts, ["--out", output])));
    for (const task of bakeTasks) {
        merge.addDependency(task);
    }
    job.addTask(merge);
}
